"""The paper's protocol as one plan: per target, several random source sets drawn from the zoo.

For each target instance, `n_sets` sets of K sources are drawn (seeded, without the target's own
instance) from the family's sources in the zoo; every transfer method runs on every set and seed,
`rpl` on the first source of each set, `mlp` once per target and seed (paper section 4.1: 3 sets x
3 seeds per instance).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from multipolar_cli.training.config import TrainConfig
from multipolar_cli.envs import EnvFamily
from multipolar_cli.errors import UserError
from multipolar_cli.envs.instances import Instance, same_dynamics
from multipolar_cli.training.jobs import TransferJob, check_sources, make_transfer_job
from multipolar_cli.zoo.refs import Source
from multipolar_cli.zoo.store import Zoo


def eligible_pool(family: EnvFamily, target: Instance, pool: Sequence[Source],
                  mix_physics: bool = False) -> list[Source]:
    """The family's sources under the target's physics (any, with `mix_physics`), its own instance left out."""
    return [e for e in pool if e.meta.family == family.name and (e.meta.instance is None or (
            (mix_physics or e.meta.instance.physics == target.physics)
            and not same_dynamics(e.meta.instance.params, target.params, e.meta.instance.physics, target.physics)))]


def source_sets(family: EnvFamily, target: Instance, pool: Sequence[Source], k: int, n_sets: int,
                seed: int, mix_physics: bool = False) -> list[list[Source]]:
    """`n_sets` different sets of k distinct sources, drawn reproducibly from (seed, target id)."""
    eligible = sorted(eligible_pool(family, target, pool, mix_physics), key=lambda e: e.meta.id)
    if k > len(eligible):
        raise UserError(f"--k {k}: only {len(eligible)} {family.name} sources in the zoo are eligible "
                        f"for target {target.id} (its own instance excluded; {target.physics} physics)")
    if n_sets > math.comb(len(eligible), k):
        raise UserError(f"--source-sets {n_sets}: {len(eligible)} eligible sources make only "
                        f"{math.comb(len(eligible), k)} different sets of {k}")
    rng = np.random.default_rng([seed, target.id])
    sets: list[list[Source]] = []
    seen: set[frozenset[int]] = set()
    while len(sets) < n_sets:
        draw = rng.choice(len(eligible), size=k, replace=False)
        if frozenset(draw.tolist()) not in seen:
            seen.add(frozenset(draw.tolist()))
            sets.append([eligible[i] for i in draw])
    return sets


def plan(family: EnvFamily, targets: Sequence[Instance], methods: Sequence[str], seeds: Sequence[int],
         cfg: TrainConfig, pool: Sequence[Source], zoo: Zoo, runs: str | Path, k: int, n_sets: int,
         sampling_seed: int = 0, instances_file: str | None = None, overwrite: bool = False,
         mix_physics: bool = False) -> list[TransferJob]:
    jobs: list[TransferJob] = []
    names: set[str] = set()
    for target in targets:
        sets = source_sets(family, target, pool, k, n_sets, sampling_seed, mix_physics) \
            if any(m != "mlp" for m in methods) else [[]]
        for sources in sets:
            for method in methods:
                check_sources(family, target, sources, method, mix_physics=mix_physics)
                for seed in seeds:
                    job = make_transfer_job(family, target, method, seed, cfg, sources, zoo, runs,
                                            instances_file, overwrite)
                    if job.name not in names:  # mlp ignores the source set: once per target and seed
                        names.add(job.name)
                        jobs.append(job)
    return jobs
