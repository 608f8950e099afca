"""Training jobs: a source for the zoo, or a target run (MLP baseline or a transfer method)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import platform
import shutil
import time
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch as th
from safetensors.numpy import save_file
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from torch import nn

from multipolar_cli import __version__
from multipolar_cli.training import claims
from multipolar_cli.training.buffers import SourcesRolloutBuffer, replay_buffer_class
from multipolar_cli.training.callbacks import (Diverged, EpisodeLog, FiniteWeights, Progress, ProgressFn, Snapshots,
                                               nonfinite_parameters)
from multipolar_cli.training.config import ACTIVATIONS, TrainConfig, resolve
from multipolar_cli.envs import DEFAULT_PHYSICS, EnvFamily, get_family
from multipolar_cli.errors import UserError
from multipolar_cli.fileio import (OWNER_FILE, atomic_write, atomic_write_json, atomic_write_text, failed_attempts,
                                  make_owned_dir, remove, small_json)
from multipolar_cli.report.runs import counts
from multipolar_cli.training.heads import METHODS, SUM_K_INNERMOST, MultipolarHead, theta_agg
from multipolar_cli.envs.instances import Instance, same_dynamics
from multipolar_cli.training.policies import MultipolarPolicy, MultipolarSACPolicy
from multipolar_cli.training.ppo import PPO
from multipolar_cli.zoo.sources import SourceActions, SourceActor, SourceBank
from multipolar_cli.zoo.refs import Source, rebuild, zoo_sources
from multipolar_cli.zoo.controllers import Controller
from multipolar_cli.zoo.store import Zoo, ZooEntry, check_fits, env_spaces, preflight_observations, save_source, tensors_hash

# ----------------------------------------------------------------------------------------------
# environments and models


def make_venv(family: EnvFamily, params: dict[str, float], cfg: TrainConfig, seed: int,
              bank: SourceBank | None = None, physics: str = DEFAULT_PHYSICS) -> VecEnv:
    """n_envs Monitor-wrapped copies of one instance -> [SourceActions] -> [VecNormalize]."""
    venv: VecEnv = make_vec_env(lambda: family.make(params, physics), n_envs=cfg.n_envs, seed=seed,
                                vec_env_cls=DummyVecEnv)
    if bank is not None:
        venv = SourceActions(venv, bank)
    if cfg.normalize_obs or cfg.normalize_reward:
        venv = VecNormalize(venv, norm_obs=cfg.normalize_obs, norm_reward=cfg.normalize_reward, gamma=cfg.gamma,
                            norm_obs_keys=["obs"] if bank is not None else None)
    return venv


def optimizer_kwargs(algorithm: str) -> dict[str, Any]:
    """SB3's default Adam settings (eps 1e-5 for PPO), with the multi-tensor ("foreach") update.

    The same arithmetic, bitwise (tests/test_policy.py), but a few kernel calls per step instead of
    ~15 per parameter tensor: on CPU torch defaults to the per-tensor loop, whose call overhead is a
    large share of a PPO update of these small networks (benchmarks/throughput.py). Every method
    gets it, `mlp` included, so comparisons between methods stay like for like.
    """
    return {"eps": 1e-5, "foreach": True} if algorithm == "ppo" else {"foreach": True}


def build_model(cfg: TrainConfig, venv: VecEnv, seed: int, method: str = "mlp") -> BaseAlgorithm:
    """PPO or SAC per the config; `mlp` is SB3's MlpPolicy, the others a MULTIPOLAR policy."""
    policy_kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch), "activation_fn": ACTIVATIONS[cfg.activation],
                                     "optimizer_kwargs": optimizer_kwargs(cfg.algorithm)}
    algo, transfer_policy = (PPO, MultipolarPolicy) if cfg.algorithm == "ppo" else (SAC, MultipolarSACPolicy)
    policy: Any = "MlpPolicy"
    buffers: dict[str, Any] = {}
    if method != "mlp":
        policy = transfer_policy
        policy_kwargs["method"] = method
        buffers = {"rollout_buffer_class": SourcesRolloutBuffer} if algo is PPO else \
            {"replay_buffer_class": replay_buffer_class(venv.observation_space)}
    model = algo(policy, venv, seed=seed, policy_kwargs=policy_kwargs, device="cpu", verbose=0, **buffers,
                 **cfg.sb3_kwargs())
    # SB3's default logger creates an empty $TMPDIR/SB3-<time> folder on every learn(); we log nothing
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def transfer_head(model: BaseAlgorithm) -> nn.Module:
    """The MULTIPOLAR/A2T head: PPO's action net, or the SAC actor's mean."""
    return model.policy.actor.mu if isinstance(model, SAC) else model.policy.action_net


def find_vecnormalize(venv: VecEnv) -> VecNormalize | None:
    while True:
        if isinstance(venv, VecNormalize):
            return venv
        if not hasattr(venv, "venv"):
            return None
        venv = venv.venv


def deterministic_actor(model: BaseAlgorithm, cfg: TrainConfig) -> SourceActor:
    """The trained policy's deterministic action path as plain data (what a zoo file stores)."""
    policy = model.policy
    space = model.action_space
    if isinstance(model, SAC):  # tanh(mu(latent_pi(s))), rescaled to the action bounds
        linears = [m for m in policy.actor.latent_pi if isinstance(m, nn.Linear)] + [policy.actor.mu]
        out = "tanh"
    else:  # PPO: argmax of the logits, or the Gaussian mean clipped to the bounds
        linears = [m for m in policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)] + [policy.action_net]
        out = "argmax" if isinstance(space, spaces.Discrete) else "clip"
    norm = find_vecnormalize(model.get_env())
    rms = norm.obs_rms if norm is not None and norm.norm_obs else None
    return SourceActor(
        weights=[l.weight.detach().cpu().numpy().copy() for l in linears],
        biases=[l.bias.detach().cpu().numpy().copy() for l in linears],
        activation=cfg.activation,
        output=out,
        obs_mean=None if rms is None else rms.mean.copy(),
        obs_var=None if rms is None else rms.var.copy(),
        obs_clip=norm.clip_obs if rms is not None else 10.0,
        obs_epsilon=norm.epsilon if rms is not None else 1e-8,
        action_low=None if out == "argmax" else space.low.astype(np.float32),
        action_high=None if out == "argmax" else space.high.astype(np.float32),
    )


HELD_WARNINGS = 100  # a bound on what `_runtime_warnings_held` keeps (a filter "always" repeats them per step)


@contextmanager
def _runtime_warnings_held() -> Iterator[None]:
    """RuntimeWarnings (NumPy's "overflow encountered in cast" from an env out of range, ...) kept back
    and shown when the block ends, unless it ends in a UserError, whose one line says why (the warnings
    before it would only repeat that), or in Ctrl-C / SIGTERM's exit. Other warnings show as they come."""
    held: list = []
    show = warnings.showwarning  # (not catch_warnings: it would also undo filters added during the run)

    def hold(message, category, filename, lineno, file=None, line=None):
        if not issubclass(category, RuntimeWarning):
            show(message, category, filename, lineno, file, line)
        elif len(held) < HELD_WARNINGS:
            held.append((message, category, filename, lineno, file, line))

    warnings.showwarning = hold
    try:
        yield
    except BaseException as e:
        if isinstance(e, UserError) or not isinstance(e, Exception):
            held.clear()
        raise
    finally:
        if warnings.showwarning is hold:  # else someone replaced it since: theirs stays
            warnings.showwarning = show
        for w in held:
            show(*w)


def _learn(model: BaseAlgorithm, timesteps: int, report: ProgressFn, extra: Sequence = ()) -> EpisodeLog:
    """Train; a run whose weights turn NaN/inf, or whose policy cannot even be evaluated any more
    (torch refuses NaN parameters: SB3's MlpPolicy's distributions check them, and sampling from NaN
    probabilities fails), ends with `UserError("diverged ...")`."""
    with _runtime_warnings_held():
        return _learn_checked(model, timesteps, report, extra)


def _learn_checked(model: BaseAlgorithm, timesteps: int, report: ProgressFn, extra: Sequence) -> EpisodeLog:
    episodes = EpisodeLog()
    try:
        model.learn(total_timesteps=timesteps, callback=[episodes, Progress(report, episodes), FiniteWeights(),
                                                         *extra])
    except Diverged as e:
        raise UserError(f"{e}{_why_nonfinite(model)} (status failed)") from None
    except (ValueError, RuntimeError, AssertionError) as e:
        first = str(e).splitlines()[0][:80] if str(e) else type(e).__name__
        bad = nonfinite_parameters(model.policy)
        if bad:
            raise UserError(f"diverged after {model.num_timesteps:,} steps: NaN or infinite weights in {bad[0]} "
                            f"({first}){_why_nonfinite(model)} (status failed)") from None
        # the env first: the sources read its observations, so NaN states make NaN source actions too
        if not _finite_observations(model):
            raise UserError(f"the environment gave NaN or infinite observations after {model.num_timesteps:,} steps: "
                            f"its parameters take the simulation out of range (status failed)") from None
        if not _finite_observations(model, "sources"):
            raise UserError(f"a source gave NaN or infinite actions after {model.num_timesteps:,} steps: its weights "
                            f"or statistics overflow float32 on these observations (status failed)") from None
        if isinstance(e, AssertionError) and _raised_in_env(e):  # e.g. Box2D refusing a degenerate body
            raise UserError(f"the environment failed after {model.num_timesteps:,} steps: {first} (its parameters "
                            f"may be out of the simulator's range; status failed)") from None
        raise
    return episodes


def _finite_observations(model: BaseAlgorithm, key: str = "obs") -> bool:
    """Whether the observations the model saw last (raw, before any normalisation) and those in its
    rollout/replay buffer are finite numbers (an episode that blew up may have been reset since);
    key="sources": the same for the sources' actions A_t of a transfer run."""
    env = model.get_env()
    seen = [getattr(env, "old_obs", None) if env is not None else None,  # VecNormalize keeps the raw ones
            getattr(model, "_last_obs", None)]
    for buffer in (getattr(model, "rollout_buffer", None), getattr(model, "replay_buffer", None)):
        seen.append(getattr(buffer, "observations", None))
    for obs in seen:
        if isinstance(obs, dict):  # {"obs": s_t, "sources": A_t}
            obs = obs.get(key)
        elif key != "obs":
            continue
        if obs is not None and not np.all(np.isfinite(obs)):
            return False
    return True


def _why_nonfinite(model: BaseAlgorithm) -> str:
    """What else was NaN or infinite when the weights were: which came first cannot be told afterwards
    (NaN weights give NaN actions, which give the env NaN states, which the sources then read)."""
    if not _finite_observations(model):
        return "; the environment had given NaN or infinite observations too (its parameters may take the simulation out of range)"
    if not _finite_observations(model, "sources"):
        return "; the sources had given NaN or infinite actions too (a source's weights or statistics may overflow float32)"
    return "; try a smaller learning_rate"


def _raised_in_env(e: BaseException) -> bool:
    import traceback

    return any(("/envs/" in f.filename and "multipolar_cli" in f.filename) or "Box2D" in f.filename
               or "gymnasium" in f.filename for f in traceback.extract_tb(e.__traceback__))


# ----------------------------------------------------------------------------------------------
# sources


@dataclass
class SourceJob:
    family: str
    instance: dict  # Instance.model_dump()
    seed: int
    config: dict  # TrainConfig.model_dump()
    zoo: str
    entry_id: str
    overwrite: bool = False
    instances_file: str | None = None

    @property
    def label(self) -> str:
        return self.entry_id

    @property
    def total_steps(self) -> int:
        return steps_trained(self.config)


def steps_trained(config: dict) -> int:
    """The env steps a run of this config trains: PPO collects whole rollouts of n_steps x n_envs,
    so SB3 goes past a budget that is not a multiple of that (a run still counts at its budget)."""
    budget = int(config["timesteps"])
    if config.get("algorithm") != "ppo":
        return budget
    rollout = int(config["n_steps"]) * int(config["n_envs"])
    return -(-budget // rollout) * rollout


def source_id(family: str, instance_id: int, seed: int, physics: str = DEFAULT_PHYSICS) -> str:
    """`cartpole-i3-s1`; under another physics than the default its name says so: `cartpole-original-i3-s1`."""
    tag = "" if physics == DEFAULT_PHYSICS else f"-{physics}"
    return f"{family}{tag}-i{instance_id}-s{seed}"


def same_training(zoo: Zoo, entry_id: str, inst: Instance, seed: int, cfg: TrainConfig) -> bool:
    """Whether the zoo's `entry_id` is what training `inst` with `seed` and `cfg` would make
    (an entry that fails its integrity check is not: it must be replaced on purpose)."""
    try:
        m = zoo.load(entry_id).meta
    except UserError:
        return False
    return (m.instance.params == inst.params and m.instance.physics == inst.physics and m.seed == seed
            and m.hyperparameters == cfg.model_dump(mode="json"))


def train_source(job: SourceJob, report: ProgressFn) -> dict[str, Any]:
    family = get_family(job.family)
    inst = Instance.model_validate(job.instance)
    cfg = resolve(family, job.config)
    venv = make_venv(family, inst.params, cfg, job.seed, physics=inst.physics)
    try:
        model = build_model(cfg, venv, job.seed)
        episodes = _learn(model, cfg.timesteps, report)
        actor = deterministic_actor(model, cfg)
    finally:
        venv.close()
    obs_spec, act_spec = env_spaces(family, inst.params)
    final = episodes.recent_mean(100)
    meta = {
        "id": job.entry_id,
        "family": family.name,
        "env_id": family.env_id,
        "instance": {"id": inst.id, "params": inst.params, "key": inst.key(family.name),
                     "file": job.instances_file, "physics": inst.physics},
        "algorithm": cfg.algorithm,
        "hyperparameters": cfg.model_dump(mode="json"),
        "seed": job.seed,
        "timesteps": int(model.num_timesteps),
        "final_return": final,
        "n_train_episodes": len(episodes.rows),
        "observation_space": obs_spec.model_dump(),
        "action_space": act_spec.model_dump(),
    }
    path = save_source(job.zoo, actor, meta, overwrite=job.overwrite)
    return {"id": job.entry_id, "path": str(path), "final_return": meta["final_return"]}


# ----------------------------------------------------------------------------------------------
# targets


@dataclass
class TransferJob:
    family: str
    instance: dict
    method: str
    seed: int
    config: dict
    sources: list[str]  # source ids (empty for "mlp")
    source_hashes: list[str]
    zoo: str
    runs: str
    name: str
    snapshots: int = 50  # theta_agg snapshots over training
    meta: dict = field(default_factory=dict)
    overwrite: bool = False  # retrain even if a complete run folder of this name exists
    source_records: list[dict] = field(default_factory=list)  # zoo.refs.Source.record(): how to find each again
    # the sources themselves (MLP data), for a worker that cannot re-resolve the references (no
    # shared filesystem); None: resolved again from `source_records`, hashes checked
    payload: list | None = None
    # with `overwrite`: the run folder (`claims.fingerprint`) when another process was training this run;
    # a complete run other than that one is then its fresh result, kept (None: it was never so)
    busy_seen: str | None = None

    @property
    def label(self) -> str:
        return self.name

    @property
    def total_steps(self) -> int:
        return steps_trained(self.config)


def check_sources(family: EnvFamily, target: Instance, entries: Sequence[Source], method: str,
                  allow_own: bool = False, mix_physics: bool = False) -> None:
    """Refuse sources that cannot be aggregated for this target, with the reason."""
    if method == "mlp":
        return
    if not entries:
        raise UserError(f"method {method} needs at least one source (--sources a,b,c)")
    ids = [e.meta.id for e in entries]
    if len(set(ids)) != len(ids):
        raise UserError(f"--sources lists {next(i for i in ids if ids.count(i) > 1)} more than once")
    used = sources_for(method, entries)  # rpl's unused sources are not its to refuse
    check_fits(family, target.params, used, target.physics)
    for e in used:
        m = e.meta
        if m.instance is None:  # a controller: not trained on any instance
            continue
        if not mix_physics and m.instance.physics != target.physics:
            raise UserError(f"source {m.id} was trained under {m.instance.physics} physics, the target runs "
                            f"{target.physics} physics (pass --mix-physics to use it anyway)")
        if not allow_own and same_dynamics(m.instance.params, target.params, m.instance.physics, target.physics):
            raise UserError(f"source {m.id} was trained on the target's own instance "
                            f"(pass --allow-own-source to use it anyway)")


def sources_for(method: str, entries: Sequence[Source]) -> list[Source]:
    """The sources a method uses: none for `mlp`, the first one for `rpl` (MULTIPOLAR, K=1), all otherwise."""
    if method == "mlp":
        return []
    return list(entries[:1]) if method == "rpl" else list(entries)


def run_name(family: str, method: str, k: int, instance_id: int, seed: int, fingerprint: dict) -> str:
    """`<family>-<method>-k<K>-i<target>-s<seed>-<digest of everything that determines the run>`."""
    digest = hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:8]
    return f"{family}-{method}-k{k}-i{instance_id}-s{seed}-{digest}"


def make_transfer_job(family: EnvFamily, target: Instance, method: str, seed: int, cfg: TrainConfig,
                      entries: Sequence[Source | ZooEntry], zoo: Zoo, runs: str | Path,
                      instances_file: str | None = None, overwrite: bool = False,
                      design: dict | None = None) -> TransferJob:
    """`design`: how a sweep chose the sources (e.g. {"name": "4-high", ...}); None for the paper's
    random sets or sources given by hand. A named design is part of the run's identity.
    Entries loaded from `zoo` (`ZooEntry`) count as referenced by their zoo ids."""
    entries = [zoo_sources(zoo, [e])[0] if isinstance(e, ZooEntry) else e for e in entries]
    used = sources_for(method, entries)
    ids = [e.meta.id for e in used]
    hashes = [e.meta.content_hash for e in used]
    config = cfg.model_dump(mode="json")
    # unset optional hyperparameters (None) and the default physics leave the identity of older runs alone
    fingerprint = {"params": target.params, "sources": hashes, "method": method, "seed": seed,
                   "config": {k: v for k, v in config.items() if v is not None}}
    if target.physics != DEFAULT_PHYSICS:
        fingerprint["physics"] = target.physics
    if design is not None and method != "mlp":
        fingerprint["design"] = design
    name = run_name(family.name, method, len(used), target.id, seed, fingerprint)
    meta: dict[str, Any] = {"instances_file": instances_file}
    if design is not None and method != "mlp":
        meta["design"] = design
    records = [e.record() for e in used]
    code = [i for i, e in enumerate(used) if isinstance(e.actor, Controller)]
    if code:  # what a controller does, for `load_target` to compare: its module's hash does not pin that
        obs = preflight_observations(family, target.params, target.physics)
        for i in code:
            records[i]["tried_on"] = {"dtype": str(obs.dtype), "observations": obs.tolist(),
                                      "actions": used[i].actor.actions(obs).tolist()}
    return TransferJob(
        family=family.name, instance=target.model_dump(), method=method, seed=seed, config=config,
        sources=ids, source_hashes=hashes, zoo=str(zoo.root), runs=str(runs), name=name,
        meta=meta, overwrite=overwrite, source_records=records,
    )


def _versions() -> dict[str, str]:
    return {"multipolar": __version__, "stable_baselines3": stable_baselines3.__version__,
            "torch": th.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "numpy_blas": numpy_blas()}


def numpy_blas_info() -> dict | None:
    """threadpoolctl's record of the BLAS NumPy loaded (its "architecture": the kernels it runs), or None."""
    from threadpoolctl import threadpool_info

    return next((i for i in threadpool_info() if i.get("user_api") == "blas" and "numpy" in i.get("filepath", "")),
                None)


def numpy_blas() -> str:
    """NumPy's BLAS and the kernels it runs, e.g. "openblas 0.3.31 SkylakeX": the source bank's matmuls
    round by them (a continuous source's actions move by ~1e-7 between kernel sets), and a host can
    choose them in advance (OPENBLAS_CORETYPE, said here when set)."""
    blas = numpy_blas_info()
    if blas is None:
        return "unknown"
    text = " ".join(str(x) for x in (blas.get("internal_api"), blas.get("version"), blas.get("architecture")) if x)
    coretype = os.environ.get("OPENBLAS_CORETYPE")
    return f"{text} (OPENBLAS_CORETYPE={coretype})" if coretype and blas.get("internal_api") == "openblas" else text


def run_transfer(job: TransferJob, report: ProgressFn) -> dict[str, Any]:
    """Train one target; its run folder appears (renamed from `<name>.partial-<random>`) only when
    complete. A failed run leaves its partial folder, status "failed", for inspection
    (`multipolar clean` removes it)."""
    final_dir = Path(job.runs) / job.name
    seen = claims.fingerprint(final_dir)  # (before the claim: a holder that lands its run after it is told)
    kept = _kept(job, final_dir, report)
    if kept is not None:
        return kept
    # one process per run (another sweep into the same folder leaves it to us, `claims`)
    claim = claims.take(job.runs, job.name)
    if claim is None:
        raise claims.RunBusy(job.name, claims.holder(job.runs, job.name) or "another process", seen)
    with claim:
        kept = _kept(job, final_dir, report)  # finished by the holder we waited for
        if kept is not None:
            return kept
        # a folder of its own: two processes given the same run never write into each other's files
        work = partial_path(Path(job.runs), job.name)
        try:
            _make_partial(work)
            status = train_into(job, work, report)
        except KeyboardInterrupt:  # the user stopped it: nothing to inspect, nothing left behind
            shutil.rmtree(work, ignore_errors=True)
            raise
        except BaseException:
            status = small_json(work / "status.json")
            if isinstance(status, dict) and status.get("status") == "failed":
                remove(failed_attempts(Path(job.runs), job.name, keep=work))  # the newest failure is the one to read
            else:  # its failure could not be written (a full disk): no record, and the older ones stay
                shutil.rmtree(work, ignore_errors=True)
            raise
        kept = not install_run(work, final_dir, job.overwrite)
    return {"name": job.name, "path": str(final_dir), "final_return": status["final_return"], "skipped": kept}


def _kept(job: TransferJob, final_dir: Path, report: ProgressFn) -> dict[str, Any] | None:
    done = run_to_keep(job)
    if done is None:
        return None
    report(done.get("timesteps", 0), done.get("final_return"))
    return kept_result(job, done)


def run_to_keep(job: TransferJob) -> dict | None:
    """The status of the complete run in the job's folder that stands for it (the name covers everything
    that determines the run), or None: train it. With `overwrite`, only a run another process made
    while this one waited for it (`busy_seen`) stands."""
    final_dir = Path(job.runs) / job.name
    if job.overwrite and (job.busy_seen is None or claims.fingerprint(final_dir) == job.busy_seen):
        return None
    return completed_run(final_dir)


def kept_result(job: TransferJob, done: dict) -> dict[str, Any]:
    return {"name": job.name, "path": str(Path(job.runs) / job.name), "final_return": done.get("final_return"),
            "skipped": True}


def partial_path(runs: Path, name: str) -> Path:
    return runs / f"{name}.partial-{uuid.uuid4().hex[:8]}"


def new_partial(runs: Path, name: str) -> Path:
    """A new `<runs>/<name>.partial-<random>` with the owning process recorded, so that one left behind
    by a killed process can be told from one still being written (`fileio.leftovers`)."""
    return _make_partial(partial_path(runs, name))


def _make_partial(work: Path) -> Path:
    return make_owned_dir(work)


def train_into(job: TransferJob, work: Path, report: ProgressFn) -> dict[str, Any]:
    """Train the job's target with `work` as its run folder: config.json, episodes, theta_agg.json,
    policy.safetensors, and status.json last ("done"; "failed" with the reason if anything raises)."""
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    try:  # a job built by hand (library use, another machine's version) is checked here too
        family = get_family(job.family)
        inst = Instance.model_validate(job.instance)
        cfg = resolve(family, job.config)
    except (UserError, ValueError) as e:
        atomic_write_json(work / "status.json", {"status": "failed", "started": started, "error": str(e)[:MAX_ERROR]})
        raise
    config = {
        "name": job.name, "env": family.name, "env_id": family.env_id, "method": job.method,
        "k": len(job.sources), "seed": job.seed, "timesteps": cfg.timesteps,
        "target": {"id": inst.id, "params": inst.params, "key": inst.key(family.name),
                   "instances_file": job.meta.get("instances_file"), "physics": inst.physics},
        "sources": job.source_records or [{"id": i, "content_hash": h} for i, h in zip(job.sources, job.source_hashes)],
        "zoo": job.zoo, "hyperparameters": job.config, "versions": _versions(),
        "numerics": numerics(job.method, len(job.sources), cfg.algorithm),
    }
    if job.meta.get("design"):
        config["design"] = job.meta["design"]
    atomic_write_json(work / "config.json", config)
    atomic_write_json(work / "status.json", {"status": "running", "started": started})
    t0 = time.monotonic()
    venv = None
    try:
        bank = None
        if job.method != "mlp":
            bank = SourceBank(job.payload if job.payload is not None else
                              [s.actor for s in rebuild(config["sources"], Zoo(job.zoo), family, trust_code=True)])
        venv = make_venv(family, inst.params, cfg, job.seed, bank, physics=inst.physics)
        model = build_model(cfg, venv, job.seed, job.method)
        extra = []
        snaps = None
        if job.method != "mlp" and isinstance(getattr(transfer_head(model), "theta_agg", None), nn.Parameter):
            snaps = Snapshots(lambda: theta_agg(transfer_head(model)), cfg.timesteps // job.snapshots)
            extra.append(snaps)
        episodes = _learn(model, cfg.timesteps, report, extra)
        write_episodes(work, episodes, config, int(model.num_timesteps))
        if snaps is not None:
            atomic_write_json(work / "theta_agg.json", {
                "timesteps": snaps.timesteps, "theta_agg": [v.tolist() for v in snaps.values]})
        save_target_policy(work / "policy.safetensors", model, config)
        status = {"status": "done", "started": started,
                  "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "timesteps": int(model.num_timesteps), "episodes": len(episodes.rows),
                  "wall_seconds": round(time.monotonic() - t0, 2),
                  "final_return": episodes.recent_mean(100)}
        atomic_write_json(work / "status.json", status)
        return status
    except KeyboardInterrupt:
        raise
    except BaseException as e:
        atomic_write_json(work / "status.json", {"status": "failed", "started": started, "error": str(e)[:MAX_ERROR]})
        raise
    finally:
        if venv is not None:
            venv.close()


def install_run(work: Path, final_dir: Path, overwrite: bool = False) -> bool:
    """Rename the finished `work` folder to `final_dir`; False if a complete run is kept there instead.

    Replacing (`overwrite`) first renames the old folder away to a `.partial-` name: a kill at any
    moment leaves either the old complete run, no run, or the new complete run under `final_dir`,
    never a folder that says "done" with files missing; the leftover is removed here or by
    `multipolar clean`. Two processes finishing the same run at once: the first rename wins and the
    other keeps it (rename onto a non-empty folder fails atomically).
    """
    old = None
    if final_dir.exists():
        if completed_run(final_dir) is not None and not overwrite:
            shutil.rmtree(work, ignore_errors=True)  # the same run finished meanwhile in another process
            return False
        old = final_dir.with_name(f"{final_dir.name}.partial-replaced-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(final_dir, old)
        except FileNotFoundError:  # another process moved it first
            old = None
    try:
        os.rename(work, final_dir)
    except OSError as e:
        if e.errno not in (errno.ENOTEMPTY, errno.EEXIST):
            raise
        shutil.rmtree(work, ignore_errors=True)  # another process installed the same run first
        return False
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    # the marker of an unfinished folder; left behind by a kill just here it is harmless
    (final_dir / OWNER_FILE).unlink(missing_ok=True)
    remove(failed_attempts(final_dir.parent, final_dir.name))  # the run is done: its failures are history
    return True


RUN_KEYS = ("name", "env", "method", "k", "seed")


# The generation of the numbers this code computes for a transfer run: bumped whenever a change alters
# a run's results bit for bit (2: the acting form of Eq. 2 and of SAC's pre-squash clip, SAC's one-op
# rescaling, sigmoid-form tanh in large source banks; 3: Eq. 2's training form summed over K innermost
# from K = 16 on, `heads.SUM_K_INNERMOST`; 4: SAC's MULTIPOLAR heads act with the training form of Eq. 2,
# not the cached matrix, from K = 2 on). A run records the generation of what it computes (`numerics`):
# plain `mlp` runs touch none of it and stay generation 1. Runs of different generations are not one
# experiment; `report` says so.
NUMERICS = 4
MAX_ERROR = 10_000  # characters of a failure's reason kept in status.json (readers take 1 MiB at most)


def numerics(method: str, k: int, algorithm: str = "ppo") -> int:
    """The numerics generation of a run of `method` with K = k sources, as it computes them: generation
    3 changed only MULTIPOLAR's heads from K = SUM_K_INNERMOST on, 4 only their SAC runs from K = 2 on.
    (At K = 1 the matrix's sum is a θa plus exact zeros, the form's θa / 1: the same numbers. At K = 2
    and 4 this host's runs also came out bitwise as before, a short sum in the same order and an exact
    division; counted as 4 all the same, as another BLAS may sum the matrix's row otherwise.)"""
    if method == "mlp":
        return 1
    if METHODS[method][0] is not MultipolarHead:
        return 2
    if algorithm == "sac" and k >= 2:
        return 4
    return 3 if k >= SUM_K_INNERMOST else 2


def config_digest(config: dict) -> str:
    """Identity of what a group of runs should share: hyperparameters (budget included), instances,
    and the numerics generation (absent before 2, so older runs keep their digests)."""
    body = {"hyperparameters": config.get("hyperparameters"), "instances": config.get("target", {}).get("instances_file")}
    if config.get("numerics", 1) != 1:
        body["numerics"] = config["numerics"]
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:12]


def write_episodes(run_dir: Path, episodes: EpisodeLog, config: dict, trained_steps: int) -> None:
    """episodes.csv for people and spreadsheets; the same columns as episodes.safetensors, whose
    metadata also carries the run's grouping keys, so `report` reads one small binary file per run
    (format 2 added physics, design and the CSV's size; `report` still reads format 1)."""
    text = episodes.csv()
    atomic_write_text(run_dir / "episodes.csv", text)
    design = config.get("design")  # how the run's sources were chosen (absent: drawn at random)
    meta = {"multipolar": json.dumps({"format": "multipolar.episodes", "format_version": 2,
                                      **{k: config[k] for k in RUN_KEYS}, "target": config["target"]["id"],
                                      "trained_steps": trained_steps, "budget": config.get("timesteps"),
                                      "config": config_digest(config),
                                      "physics": config["target"].get("physics", DEFAULT_PHYSICS),
                                      "design": design.get("name") if isinstance(design, dict) else design,
                                      "csv_bytes": len(text.encode())})}
    atomic_write(run_dir / "episodes.safetensors", lambda p: save_file(episodes.arrays(), str(p), metadata=meta))


def completed_run(run_dir: Path) -> dict | None:
    """The status of a finished run folder whose files agree with it (as `report` counts runs), or None:
    a damaged run is trained again, not kept. (Not its policy: results/table7's runs are kept without.)"""
    status = small_json(run_dir / "status.json")
    if not (isinstance(status, dict) and status.get("status") == "done"):
        return None
    return status if counts(run_dir) else None


def save_target_policy(path: Path, model: BaseAlgorithm, config: dict) -> None:
    """The trained target as safetensors: policy weights, its observation statistics, its config."""
    tensors = {f"policy.{k}": v.detach().cpu().contiguous().numpy() for k, v in model.policy.state_dict().items()}
    norm = find_vecnormalize(model.get_env())
    obs_norm = None
    if norm is not None and norm.norm_obs:
        rms = norm.obs_rms["obs"] if isinstance(norm.obs_rms, dict) else norm.obs_rms
        tensors["obs_norm.mean"] = rms.mean.astype(np.float64)
        tensors["obs_norm.var"] = rms.var.astype(np.float64)
        obs_norm = {"clip": float(norm.clip_obs), "epsilon": float(norm.epsilon)}
    body = {"format": "multipolar.target", "format_version": 2, **config, "obs_norm": obs_norm}
    meta = {"multipolar": json.dumps({**body, "content_hash": tensors_hash(tensors, body)})}
    atomic_write(path, lambda p: save_file(tensors, str(p), metadata=meta))


JOB_RUNNERS: dict[type, Callable[[Any, ProgressFn], dict[str, Any]]] = {
    SourceJob: train_source,
    TransferJob: run_transfer,
}


def execute(job: Any, report: ProgressFn) -> dict[str, Any]:
    return JOB_RUNNERS[type(job)](job, report)
