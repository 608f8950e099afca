"""The paper's protocol as one plan: per target, several random source sets drawn from the zoo.

For each target instance, `n_sets` sets of K sources are drawn (seeded, without the target's own
instance) from the family's sources; every transfer method runs on every set and seed, `rpl` on the
first source of each set, `mlp` once per target and seed (paper section 4.1: 3 sets x 3 seeds per
instance). The paper's other experiments are designs of the same plan:

- several K in one sweep (paper Table 4: K = 4, 8, 16), each K with sets of its own;
- source quality (Table 3): sets drawn from a pool of high-performing sources (final return in their
  own instance at least `high_above`) and one of low-performing ones (at most `low_below`):
  "4-high", "2-high-2-low", "4-low", ...; K is the sum;
- the ablations (Table 2): methods `multipolar-fixed-agg` and `multipolar-no-aux-state` in the
  method list run on the very sets and seeds the full method gets.

A run records its design (`config.json` "design"), so `report` groups by it.
"""

from __future__ import annotations

import math
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from multipolar_cli.envs import EnvFamily
from multipolar_cli.envs.instances import Instance, same_dynamics
from multipolar_cli.errors import UserError
from multipolar_cli.training.config import TrainConfig
from multipolar_cli.training.jobs import TransferJob, check_sources, make_transfer_job
from multipolar_cli.zoo.refs import Source
from multipolar_cli.zoo.store import Zoo

RANDOM = "random"
QUALITY = re.compile(r"(?:(?P<high>\d+)-high)?-?(?:(?P<low>\d+)-low)?")


@dataclass(frozen=True)
class Design:
    """How the sources of a set are chosen: `random` K of the pool, or `high` + `low` from the two pools."""

    name: str
    k: int
    high: int = 0
    low: int = 0

    @property
    def quality(self) -> bool:
        return self.name != RANDOM

    def record(self, high_above: float | None, low_below: float | None) -> dict | None:
        if not self.quality:
            return None  # the paper's protocol: runs keep the identity they always had
        return {"name": self.name, "high": self.high, "low": self.low, "high_above": high_above,
                "low_below": low_below}


def parse_design(name: str, ks: Sequence[int]) -> list[Design]:
    """`random` (one design per K) or `<n>-high`, `<n>-low`, `<n>-high-<m>-low`."""
    name = name.strip()
    if name == RANDOM:
        return [Design(RANDOM, k) for k in ks]
    m = QUALITY.fullmatch(name)
    if not name or m is None or not (m.group("high") or m.group("low")):
        raise UserError(f"--designs: {name!r} is not 'random' or e.g. 4-high, 2-high-2-low, 4-low")
    high, low = int(m.group("high") or 0), int(m.group("low") or 0)
    if high + low < 1:
        raise UserError(f"--designs: {name!r} draws no source")
    return [Design(name, high + low, high, low)]


def eligible_pool(family: EnvFamily, target: Instance, pool: Sequence[Source],
                  mix_physics: bool = False) -> list[Source]:
    """The family's sources under the target's physics (any, with `mix_physics`), its own instance left out."""
    return [e for e in pool if e.meta.family == family.name and (e.meta.instance is None or (
            (mix_physics or e.meta.instance.physics == target.physics)
            and not same_dynamics(e.meta.instance.params, target.params, e.meta.instance.physics, target.physics)))]


def _draw(rng: np.random.Generator, pools: Sequence[tuple[list[Source], int]], n_sets: int,
          what: str) -> list[list[Source]]:
    """`n_sets` different sets, each with `n` distinct sources from each (pool, n)."""
    possible = math.prod(math.comb(len(p), n) for p, n in pools)
    if n_sets > possible:
        raise UserError(f"--source-sets {n_sets}: {what} make only {possible} different sets")
    sets: list[list[Source]] = []
    seen: set[frozenset[str]] = set()
    while len(sets) < n_sets:
        chosen = [p[i] for p, n in pools for i in rng.choice(len(p), size=n, replace=False)]
        key = frozenset(s.meta.id for s in chosen)
        if key not in seen:
            seen.add(key)
            sets.append(chosen)
    return sets


def source_sets(family: EnvFamily, target: Instance, pool: Sequence[Source], k: int, n_sets: int,
                seed: int, mix_physics: bool = False, design: Design | None = None,
                high_above: float | None = None, low_below: float | None = None) -> list[list[Source]]:
    """`n_sets` different sets of k distinct sources, drawn reproducibly from (seed, target id[, design])."""
    design = design or Design(RANDOM, k)
    eligible = sorted(eligible_pool(family, target, pool, mix_physics), key=lambda e: e.meta.id)
    where = f"for target {target.id} (its own instance excluded; {target.physics} physics)"
    if not design.quality:
        if design.k > len(eligible):
            raise UserError(f"--k {design.k}: only {len(eligible)} {family.name} sources in the zoo are eligible {where}")
        rng = np.random.default_rng([seed, target.id])
        return _draw(rng, [(eligible, design.k)], n_sets, f"{len(eligible)} eligible sources")
    if high_above is None or low_below is None:
        raise UserError(f"--designs {design.name}: give the pools' thresholds, --high-above and --low-below")
    scored = [e for e in eligible if e.meta.final_return is not None]
    high = [e for e in scored if e.meta.final_return >= high_above]
    low = [e for e in scored if e.meta.final_return <= low_below]
    for pool_, n, label in ((high, design.high, f"high (final return >= {high_above:g})"),
                            (low, design.low, f"low (final return <= {low_below:g})")):
        if n > len(pool_):
            raise UserError(f"--designs {design.name}: the {label} pool holds {len(pool_)} sources {where}, "
                            f"{n} needed")
    rng = np.random.default_rng([seed, target.id, zlib.crc32(design.name.encode())])
    return _draw(rng, [(high, design.high), (low, design.low)], n_sets,
                 f"{len(high)} high and {len(low)} low sources")


def plan(family: EnvFamily, targets: Sequence[Instance], methods: Sequence[str], seeds: Sequence[int],
         cfg: TrainConfig, pool: Sequence[Source], zoo: Zoo, runs: str | Path, k: int | Sequence[int], n_sets: int,
         sampling_seed: int = 0, instances_file: str | None = None, overwrite: bool = False,
         mix_physics: bool = False, designs: Sequence[str] = (RANDOM,), high_above: float | None = None,
         low_below: float | None = None) -> list[TransferJob]:
    ks = [k] if isinstance(k, int) else list(k)
    chosen = [d for name in dict.fromkeys(designs) for d in parse_design(name, ks)]
    if high_above is not None and low_below is not None and low_below > high_above:
        raise UserError("--low-below must not exceed --high-above")
    jobs: list[TransferJob] = []
    names: set[str] = set()
    transfer = any(m != "mlp" for m in methods)
    for target in targets:
        for design in chosen if transfer else [Design(RANDOM, ks[0])]:
            sets = source_sets(family, target, pool, design.k, n_sets, sampling_seed, mix_physics, design,
                               high_above, low_below) if transfer else [[]]
            for sources in sets:
                for method in methods:
                    check_sources(family, target, sources, method, mix_physics=mix_physics)
                    for seed in seeds:
                        job = make_transfer_job(family, target, method, seed, cfg, sources, zoo, runs,
                                                instances_file, overwrite, design.record(high_above, low_below))
                        if job.name not in names:  # mlp ignores the source set: once per target and seed
                            names.add(job.name)
                            jobs.append(job)
    return jobs
