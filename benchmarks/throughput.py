"""Throughput of MULTIPOLAR against plain SB3 PPO/SAC: CPU time, interleaved pairs, a CI on the ratio.

    .venv/bin/python benchmarks/throughput.py --quick --envs cartpole   # a first look (~1 min)
    .venv/bin/python benchmarks/throughput.py --quick                   # all four envs, K = 4 (~20 min)
    .venv/bin/python benchmarks/throughput.py                           # K = 1, 4, 16, 64, PAIRS (hours)
    .venv/bin/python benchmarks/throughput.py --envs cartpole --k 4,16,64 --json out.json
    .venv/bin/python benchmarks/throughput.py --envs cartpole --k 64 --repeats 3 --no-acting

Measurement. For each env and K, a plain model and a MULTIPOLAR model are built in this process
and both warmed up. Each pair then trains both models for one chunk, continuing the same runs
(`learn(..., reset_num_timesteps=False)`, so both stay at the same point of training; a chunk is a
whole number of rollouts + updates for PPO, or env steps with their gradient steps for SAC), in
lockstep (`Lockstep`): the two training loops run in two threads that hand a baton to each other
every 8 env or optimizer steps (`LOCKSTEP`), so only one runs at a time and both see the host's
speed of the same few tens of milliseconds; a pair is two such chunks, each model going first once.
The process is pinned to one CPU. A chunk's cost is the CPU time of the model's own thread
(`time.thread_time`, one torch and BLAS thread) inside the training loop (`collect_rollouts` +
`train`), less the hand-overs: time spent waiting for a CPU is not counted, which wall time would.
The ratio of a pair is plain CPU time / MULTIPOLAR CPU time for the same env steps (a throughput
ratio); the table gives the median over pairs with a 95 % bootstrap CI (scipy, percentile, pairs
resampled). That CI is one process's: between two processes of the same code a ratio can move by
1-1.5 % (2026-12-21), more than the CI's width. `--repeats R` measures each training row in R fresh
processes, one after another, and pools their pairs; its CI resamples the processes, then the pairs
within each (`hierarchical_median`), so it covers those offsets too, and each process's figure is
printed below the table.

Why lockstep: this host's speed changes by tens of percent within milliseconds, and its two vCPUs
run at different speeds. Alternating whole chunks (`--lockstep 0`: A B B A ..., the order flipping
per pair), CartPole K = 4 pair ratios spread from 0.61 to 1.75 on 2026-12-19; pinned and in
lockstep, over ±2 points in the same hour. Turns that are too short share the caches too finely:
each model then finds the other's data there, which adds about the same time to both and lifts the
ratio towards 1 (CartPole K = 64: 0.871 handing over at every step, 0.854 every 8, 0.845 every 64,
0.852 alternating whole chunks the day before). Pinning is done at start-up, before NumPy and torch
start their threads (`pin_to_one_cpu`).

The reference is plain SB3 PPO/SAC with SB3's own `MlpPolicy`, the env's preset hyperparameters
and the optimizer setting every `multipolar` run uses (`training.jobs.build_model(method="mlp")`);
MULTIPOLAR is `build_model(method="multipolar")` over a `SourceActions` env, as `multipolar
transfer` builds it. Source policies are random MLPs of the zoo's architecture, with observation
statistics where the env's preset normalises (as the zoo's): speed does not depend on their skill.
`--sb3-default` adds plain PPO/SAC with SB3's own default optimizer settings against the reference.

NumPy's BLAS kernels set the source bank's speed, and a host may choose them in advance
(OPENBLAS_CORETYPE): the header names them and who chose them. To measure NumPy as it ships on such a
host, unset the variables in this command alone: `env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE ...`.

Acting: deterministic actions of a target (`Target.act`: its normalisation, the K sources, the
policy) against a plain MLP target of the same size through the same `Target.act`, for a batch of
1 and of 1,024 raw observations; also interleaved pairs of CPU-timed blocks, median ratio and CI.
A second reference is what an SB3 user calls to act with that plain MLP: VecNormalize's arithmetic,
then `policy.predict(obs, deterministic=True)` (the "SB3 predict" column). The acting goal (0.8 at
batch 1, K <= 16) is checked on that one: it is how the goal's "0.5x one MLP" was measured (the
first version of this file timed `model.predict` of both). `Target.act` of a plain MLP is our own,
leaner path; the ratio to it is printed as the stricter figure.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import threading
import time
import warnings

from pinning import pin_to_one_cpu

if __name__ == "__main__":
    pin_to_one_cpu(sys.argv)

import numpy as np  # noqa: E402

from multipolar_cli.deploy.target import Target  # noqa: E402
from multipolar_cli.envs import get_family  # noqa: E402
from multipolar_cli.fileio import atomic_write_json  # noqa: E402
from multipolar_cli.training.config import resolve  # noqa: E402
from multipolar_cli.training.jobs import build_model, make_venv  # noqa: E402
from multipolar_cli.training.runner import set_threads  # noqa: E402
from multipolar_cli.zoo.sources import SourceActor, SourceBank, normalize_obs  # noqa: E402

ENVS = ("cartpole", "acrobot", "hopper", "lunarlander")
# env steps per timed chunk: one rollout + update (PPO; rounded up to whole rollouts), or SAC steps with their
# gradient steps; a pair is two chunks per model in lockstep (`Lockstep`), each model going first once.
# Lockstep pairs what the host's drift does to both models within milliseconds, so a few pairs resolve a
# ratio: CartPole K = 4 pair ratios spread by about +-2 points, against +-40 alternating whole chunks.
CHUNK = {"cartpole": 256, "acrobot": 4096, "hopper": 16384, "ant": 2048, "pendulum-swingup": 16384,
         "lunarlander": 100}
# switch points per lockstep turn: handing over at every step (1) shares the caches so finely that it adds
# the same cold-cache time to both models and lifts a ratio towards 1 (CartPole K = 64, 2026-12-19: 0.871
# at 1, 0.854 at 8, 0.845 (+-1.7) at 64, 0.852 alternating whole chunks); 8 keeps the noise at +-0.5 points
LOCKSTEP = 8
PAIRS = {"cartpole": 40, "acrobot": 20, "hopper": 6, "lunarlander": 40}  # default pairs per row (else 20)
# throughput ratio lines (issue 15); K = 1 has none of its own
GOALS = {4: 0.95, 16: 0.93, 64: 0.9}
ACT_GOAL = 0.8  # batch-1 acting for K <= 16
SB3_DEFAULT = -1  # plain PPO/SAC exactly as SB3 ships it (its default optimizer settings)


def random_sources(k: int, obs_dim: int, d: int, hidden: list[int], activation: str, output: str,
                   low=None, high=None, seed: int = 0, obs_stats: bool = True) -> list[SourceActor]:
    rng = np.random.default_rng(seed)
    sizes = [obs_dim, *hidden, d]
    out = []
    for _ in range(k):
        w = [(rng.normal(size=(sizes[i + 1], sizes[i])) / np.sqrt(sizes[i])).astype(np.float32)
             for i in range(len(sizes) - 1)]
        b = [np.zeros(sizes[i + 1], np.float32) for i in range(len(sizes) - 1)]
        mean, var = (rng.normal(size=obs_dim), rng.uniform(0.5, 2, size=obs_dim)) if obs_stats else (None, None)
        out.append(SourceActor(w, b, activation, output, obs_mean=mean, obs_var=var, action_low=low, action_high=high))
    return out


def sources_for(family_name: str, k: int) -> SourceBank:
    family = get_family(family_name)
    cfg = resolve(family)
    env = family.make(mid_params(family))
    obs_dim = env.observation_space.shape[0]
    stats = cfg.normalize_obs  # like the zoo's sources: observation statistics only where the preset normalises
    if hasattr(env.action_space, "n"):
        return SourceBank(random_sources(k, obs_dim, int(env.action_space.n), cfg.net_arch, cfg.activation, "argmax",
                                         obs_stats=stats))
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    output = "tanh" if cfg.algorithm == "sac" else "clip"
    return SourceBank(random_sources(k, obs_dim, len(low), cfg.net_arch, cfg.activation, output, low, high,
                                     obs_stats=stats))


def mid_params(family) -> dict[str, float]:
    return {p.name: (p.low + p.high) / 2 for p in family.params}


def sb3_as_shipped(cfg, venv):
    """SB3's PPO/SAC with MlpPolicy and nothing of ours: the preset's hyperparameters, SB3's defaults."""
    from stable_baselines3.common.logger import Logger

    from multipolar_cli.training.config import ACTIVATIONS
    from multipolar_cli.training.ppo import PPO  # the preset's value loss needs it; SB3's train() otherwise
    from stable_baselines3 import SAC

    algo = PPO if cfg.algorithm == "ppo" else SAC
    model = algo("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **cfg.sb3_kwargs(),
                 policy_kwargs={"net_arch": list(cfg.net_arch), "activation_fn": ACTIVATIONS[cfg.activation]})
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def make_model(family_name: str, k: int, chunk: int | None = None):
    """(model, chunk, warm-up steps): plain (k = 0), MULTIPOLAR over k random sources, or SB3 as shipped."""
    family = get_family(family_name)
    cfg = resolve(family)
    bank = sources_for(family_name, k) if k > 0 else None
    venv = make_venv(family, mid_params(family), cfg, seed=0, bank=bank)
    model = sb3_as_shipped(cfg, venv) if k == SB3_DEFAULT else \
        build_model(cfg, venv, seed=0, method="multipolar" if k > 0 else "mlp")
    chunk = chunk or CHUNK[family_name]
    if cfg.algorithm == "ppo":
        rollout = cfg.n_steps * cfg.n_envs
        chunk = rollout * max(1, math.ceil(chunk / rollout))
        warm = rollout
    else:  # past learning_starts, so that every timed step also takes its gradient step
        warm = cfg.learning_starts + cfg.batch_size
    return model, chunk, warm


def bootstrap_median(ratios: list[float], seed: int = 0) -> tuple[float, float, float]:
    """Median of the pair ratios with its 95 % bootstrap CI (percentile; pairs resampled)."""
    from scipy import stats

    x = np.asarray(ratios, dtype=np.float64)
    if len(x) < 3:
        return float(np.median(x)), float("nan"), float("nan")
    res = stats.bootstrap((x,), np.median, n_resamples=10_000, confidence_level=0.95, method="percentile",
                          random_state=np.random.default_rng(seed))
    return float(np.median(x)), float(res.confidence_interval.low), float(res.confidence_interval.high)


def hierarchical_median(runs: list[list[float]], n: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """Median of the pooled pair ratios of R runs (processes), with a 95 % bootstrap CI that resamples the
    runs and then the pairs within each (percentile). A run's own CI covers only its pairs' spread; between
    two processes of the same code the ratio can move by more (the memory layout, the host's state), and
    this CI covers that too: with a single run it is that run's pair CI."""
    rng = np.random.default_rng(seed)
    runs = [np.asarray(r, dtype=np.float64) for r in runs]
    stats = np.empty(n)
    for i in range(n):
        picked = [runs[j] for j in rng.integers(len(runs), size=len(runs))]
        stats[i] = np.median(np.concatenate([rng.choice(r, size=len(r)) for r in picked]))
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return float(np.median(np.concatenate(runs))), float(lo), float(hi)


def repeated_training_row(env: str, k: int, pairs: int, args, log) -> dict:
    """One training row measured in `args.repeats` fresh processes of this script, one after another (each
    pinned and warmed up anew), pooled: `hierarchical_median` over their pairs, each run's own figure kept."""
    import subprocess
    import tempfile
    from pathlib import Path

    rows = []
    for r in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "row.json"
            cmd = [sys.executable, "-u", os.path.abspath(__file__), "--envs", env, f"--k={k}", "--pairs", str(pairs),
                   "--lockstep", str(args.lockstep), "--no-acting", "--json", str(out)]
            cmd += ["--chunk", str(args.chunk)] if args.chunk else []
            cmd += ["--cpu", str(args.cpu)] if args.cpu is not None else []
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)  # (its pairs are logged to stderr)
            rows.append(json.loads(out.read_text())["training"][0])
        log(f"{env} K={k} run {r + 1}/{args.repeats}: ratio {rows[-1]['ratio']:.3f} "
            f"({rows[-1]['ci_low']:.3f}-{rows[-1]['ci_high']:.3f})")
    med, lo, hi = hierarchical_median([row["ratios"] for row in rows])
    return {**rows[0], "ratio": med, "ci_low": lo, "ci_high": hi, "pairs": sum(row["pairs"] for row in rows),
            "plain_steps_per_cpu_s": float(np.median([row["plain_steps_per_cpu_s"] for row in rows])),
            "steps_per_cpu_s": float(np.median([row["steps_per_cpu_s"] for row in rows])),
            "ratios": [x for row in rows for x in row["ratios"]], "repeats": len(rows),
            "runs": [{key: row[key] for key in ("ratio", "ci_low", "ci_high", "pairs")} for row in rows]}


def cpu_seconds(fn) -> float:
    gc.collect()
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


class LoopClock:
    """CPU time of a model's training loop only: its `collect_rollouts` and `train` calls (PPO and SAC
    alike), not `learn`'s per-call setup, which a short chunk would otherwise count in both models."""

    def __init__(self, model):
        self.seconds = 0.0
        for name in ("collect_rollouts", "train"):
            setattr(model, name, self._timed(getattr(model, name)))

    def _timed(self, fn):
        def wrapper(*args, **kwargs):
            t0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.process_time() - t0

        return wrapper

    def run(self, fn) -> float:
        gc.collect()
        before = self.seconds
        fn()
        return self.seconds - before


def optimizers(model) -> list:
    """The torch optimizers a model steps: PPO's one, SAC's actor, critic and entropy coefficient."""
    found = [getattr(model.policy, "optimizer", None), getattr(getattr(model, "actor", None), "optimizer", None),
             getattr(getattr(model, "critic", None), "optimizer", None), getattr(model, "ent_coef_optimizer", None)]
    return [o for o in found if o is not None]


class Lockstep:
    """Two models train at once in two threads that take turns every `every` switch points (each env
    step, through SB3's callback, and each optimizer step), so both see the host's speed of the same
    few milliseconds; alternating whole chunks sees it seconds apart, and this host's speed drifts by
    tens of percent over seconds. Only one thread runs at a time (a baton), so neither model shares a
    CPU with the other. A model's cost is the CPU time of its own thread (`time.thread_time`) inside
    `collect_rollouts` + `train`, minus the CPU of the hand-overs themselves."""

    def __init__(self, models, every: int):
        from stable_baselines3.common.callbacks import BaseCallback

        self.models, self.every = list(models), every
        self.cond = threading.Condition()
        self.turn: int | None = None
        self.active: set[int] = set()
        self.seconds = {id(m): 0.0 for m in models}
        self.handover_cpu = {id(m): 0.0 for m in models}
        self.points = {id(m): 0 for m in models}
        lockstep = self

        class Point(BaseCallback):
            def __init__(self, model):
                super().__init__()
                self.key = id(model)

            def _on_step(self) -> bool:
                lockstep.point(self.key)
                return True

        self.callbacks = {id(m): Point(m) for m in models}
        for m in models:
            for name in ("collect_rollouts", "train"):
                setattr(m, name, self._timed(id(m), getattr(m, name)))
            for opt in optimizers(m):
                opt.register_step_post_hook(lambda *_, key=id(m): self.point(key))

    def _timed(self, key: int, fn):
        def wrapper(*args, **kwargs):
            t0, h0 = time.thread_time(), self.handover_cpu[key]
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[key] += time.thread_time() - t0 - (self.handover_cpu[key] - h0)

        return wrapper

    def point(self, key: int) -> None:
        self.points[key] += 1
        if self.points[key] % self.every == 0:
            t0 = time.thread_time()
            with self.cond:
                self._pass_from(key)
                self.cond.wait_for(lambda: self.turn == key or len(self.active) < 2)
            self.handover_cpu[key] += time.thread_time() - t0

    def _pass_from(self, key: int) -> None:
        others = self.active - {key}
        if others:
            self.turn = others.pop()
            self.cond.notify_all()

    def run(self, first, chunk: int) -> dict[int, float]:
        """Both models train `chunk` more env steps, `first` taking the first turn: CPU seconds each."""
        gc.collect()
        before = dict(self.seconds)
        self.turn, self.active = id(first), {id(m) for m in self.models}
        self.points = {id(m): 0 for m in self.models}  # each run starts on a whole turn
        errors: list[BaseException] = []

        def train(model):
            key = id(model)
            with self.cond:
                self.cond.wait_for(lambda: self.turn == key)
            try:
                model.learn(chunk, reset_num_timesteps=False, callback=self.callbacks[key])
            except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
                errors.append(e)
            finally:
                with self.cond:
                    self._pass_from(key)
                    self.active.discard(key)
                    self.cond.notify_all()

        threads = [threading.Thread(target=train, args=(m,)) for m in self.models]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        return {k: self.seconds[k] - before[k] for k in self.seconds}


def training_pairs(env: str, k: int, pairs: int, chunk: int | None, log, every: int = 0) -> dict:
    """CPU-timed chunks of a plain model and a MULTIPOLAR (or SB3-default) one: in lockstep (`every` > 0:
    `Lockstep`), or alternating whole chunks (A B B A ...)."""
    (ref, chunk, warm), (other, _, _) = make_model(env, 0, chunk), make_model(env, k, chunk)
    for m in (ref, other):
        m.learn(warm, reset_num_timesteps=False)
    t_ref, t_other = [], []
    if every > 0:
        lock = Lockstep((ref, other), every)
        for i in range(pairs):  # a pair: one chunk with each model going first (the first runs ~3 % slower)
            a, b = lock.run(ref, chunk), lock.run(other, chunk)
            t_ref.append(a[id(ref)] + b[id(ref)])
            t_other.append(a[id(other)] + b[id(other)])
            log(f"{env} K={k} pair {i}: plain {2 * chunk / t_ref[-1]:,.0f}, other {2 * chunk / t_other[-1]:,.0f} "
                f"steps/s (CPU), ratio {t_ref[-1] / t_other[-1]:.3f}")
    else:
        clocks = {id(m): LoopClock(m) for m in (ref, other)}
        for i in range(pairs):
            order = [(ref, t_ref), (other, t_other)]
            for model, times in (order if i % 2 == 0 else order[::-1]):
                times.append(clocks[id(model)].run(lambda: model.learn(chunk, reset_num_timesteps=False)))
            log(f"{env} K={k} pair {i}: plain {chunk / t_ref[-1]:,.0f}, other {chunk / t_other[-1]:,.0f} steps/s "
                f"(CPU), ratio {t_ref[-1] / t_other[-1]:.3f}")
    for m in (ref, other):
        m.env.close()
    ratios = [a / b for a, b in zip(t_ref, t_other)]
    med, lo, hi = bootstrap_median(ratios)
    steps = 2 * chunk if every > 0 else chunk  # env steps per model per pair
    return {"env": env, "algorithm": resolve(get_family(env)).algorithm,
            "method": "sb3-default" if k == SB3_DEFAULT else "multipolar", "K": max(k, 0), "chunk": chunk,
            "plain_steps_per_cpu_s": steps / float(np.median(t_ref)),
            "steps_per_cpu_s": steps / float(np.median(t_other)),
            "ratio": med, "ci_low": lo, "ci_high": hi, "goal": GOALS.get(k) if k > 0 else None,
            "pairs": pairs, "lockstep": every, "ratios": [round(r, 4) for r in ratios]}


def make_target(env: str, k: int) -> tuple[Target, int]:
    """An untrained target (sources + policy, or one MLP for k = 0) as `load_target` builds it."""
    family = get_family(env)
    cfg = resolve(family).model_copy(update={"n_envs": 1})
    bank = sources_for(env, k) if k else None
    venv = make_venv(family, mid_params(family), cfg, seed=0, bank=bank)
    with warnings.catch_warnings():  # one env: SB3 warns that its rollout is shorter than a minibatch
        warnings.filterwarnings("ignore", "You have specified a mini-batch size")
        model = build_model(cfg, venv, seed=0, method="multipolar" if k else "mlp")
    obs_dim = family.make(mid_params(family)).observation_space.shape[0]
    rng = np.random.default_rng(1)
    stats = (rng.normal(size=obs_dim), rng.uniform(0.5, 2, size=obs_dim)) if cfg.normalize_obs else (None, None)
    model.policy.set_training_mode(False)
    venv.close()
    return Target(family, {}, model.policy, bank, *stats), obs_dim


def acting_pairs(env: str, k: int, batch: int, pairs: int, block_s: float, log) -> dict:
    """Interleaved CPU-timed blocks of `Target.act` calls: a plain MLP target, then the K-source target."""
    (mlp, obs_dim), (target, _) = make_target(env, 0), make_target(env, k)
    raw = np.random.default_rng(0).normal(size=(batch, obs_dim)).astype(np.float32)
    obs = raw[0] if batch == 1 else raw  # batch 1: one observation, as an agent acting in an env passes it

    class SB3Predict:  # the plain MLP as an SB3 user acts with it: normalise as VecNormalize, then predict
        def act(self, o):
            if mlp.obs_mean is not None:
                o = normalize_obs(o, mlp.obs_mean, np.sqrt(mlp.obs_var + mlp.obs_epsilon), mlp.obs_clip)
            return mlp.policy.predict(o, deterministic=True)[0]

    sb3 = SB3Predict()
    target.act(obs), mlp.act(obs), sb3.act(obs)
    n, t0 = 0, time.process_time()
    while time.process_time() - t0 < block_s / 4:  # calls per block: ~block_s of CPU for the target
        target.act(obs)
        n += 1
    n *= 4

    def block(t):
        for _ in range(n):
            t.act(obs)

    t_mlp, t_target, t_sb3 = [], [], []
    for i in range(pairs):
        order = [(mlp, t_mlp), (target, t_target), (sb3, t_sb3)]
        for t, times in (order if i % 2 == 0 else order[::-1]):
            times.append(cpu_seconds(lambda: block(t)))
    ratios = [a / b for a, b in zip(t_mlp, t_target)]
    med, lo, hi = bootstrap_median(ratios)
    sb3_med, sb3_lo, sb3_hi = bootstrap_median([a / b for a, b in zip(t_sb3, t_target)])
    log(f"{env} acting K={k} batch {batch}: ratio {med:.3f} ({lo:.3f}-{hi:.3f}); "
        f"to SB3 predict {sb3_med:.3f} ({sb3_lo:.3f}-{sb3_hi:.3f})")
    return {"env": env, "K": k, "batch": batch, "mlp_actions_per_cpu_s": n * batch / float(np.median(t_mlp)),
            "actions_per_cpu_s": n * batch / float(np.median(t_target)), "ratio": med, "ci_low": lo, "ci_high": hi,
            "sb3_predict_actions_per_cpu_s": n * batch / float(np.median(t_sb3)),
            "sb3_ratio": sb3_med, "sb3_ci_low": sb3_lo, "sb3_ci_high": sb3_hi,
            "goal": ACT_GOAL if batch == 1 and k <= 16 else None, "goal_ci": ("sb3_ci_low", "sb3_ci_high"),
            "ratios": [round(r, 4) for r in ratios]}


def host_kernels() -> dict:
    """What decides the bank's kernels, so that a table says which machine it is from."""
    import torch

    from multipolar_cli.training.jobs import numpy_blas_info
    from multipolar_cli.zoo.sources import numpy_has_simd_tanh

    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        import platform

        cpu = platform.processor() or platform.machine()
    blas = numpy_blas_info()
    return {"cpu": cpu, "numpy": np.__version__, "numpy_simd_tanh": numpy_has_simd_tanh(),
            "torch": torch.__version__,
            "numpy_blas": None if blas is None else f"{blas['internal_api']} {blas['version']}",
            "numpy_blas_kernels": None if blas is None else blas.get("architecture"),
            "blas_env": {v: os.environ[v] for v in BLAS_ENV if v in os.environ}}


# the host may choose OpenBLAS's kernels in advance (some of ours do, for old OpenBLAS builds): the bank's
# matmuls then run them, whatever this CPU could (AVX2 "Haswell" kernels on an AVX-512 CPU: 2.2x the time of
# the bank's 64x64 layer at Acrobot K = 16 and 64, 2026-12-24)
BLAS_ENV = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def describe_host(host: dict) -> str:
    """One line: the CPU, NumPy's BLAS and the kernels it runs (and who chose them), torch."""
    blas = host.get("numpy_blas") or "no BLAS found"
    if host.get("numpy_blas_kernels"):
        blas += f" {host['numpy_blas_kernels']} kernels"
    if host.get("blas_env"):
        blas += " (set by " + ", ".join(f"{k}={v}" for k, v in host["blas_env"].items()) + ")"
    return (f"{host['cpu']}; NumPy {host['numpy']} with {blas}, tanh SIMD "
            f"{'yes' if host['numpy_simd_tanh'] else 'no'}; torch {host['torch']}")


def verdict(r: dict) -> str:
    if r["goal"] is None:
        return ""
    lo, hi = (r[key] for key in r.get("goal_ci", ("ci_low", "ci_high")))
    if lo >= r["goal"]:
        return "met"
    return "missed" if hi < r["goal"] else "unclear"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--k", default="1,4,16,64")
    ap.add_argument("--pairs", type=int, default=None, help="interleaved pairs per row (default per env, "
                    "PAIRS; quick at most 10)")
    ap.add_argument("--chunk", type=int, default=None, help="env steps per timed chunk (default per env)")
    ap.add_argument("--lockstep", type=int, default=LOCKSTEP, metavar="N",
                    help="train each pair's two models at once, taking turns every N env/optimizer steps "
                    "(default LOCKSTEP); 0 alternates whole chunks instead")
    ap.add_argument("--cpu", type=int, default=None, help="the one CPU to run on (default: the last allowed); "
                    "-1 lets the scheduler move the threads (applied at start-up: `pin_to_one_cpu`)")
    ap.add_argument("--quick", action="store_true", help="a first look: K = 4 (unless --k), at most 10 pairs")
    ap.add_argument("--sb3-default", action="store_true", help="also SB3 as shipped against the reference")
    ap.add_argument("--no-training", action="store_true")
    ap.add_argument("--no-acting", action="store_true")
    ap.add_argument("--repeats", type=int, default=1, metavar="R",
                    help="measure each training row in R fresh processes, one after another, and pool them: the "
                    "CI then covers the offsets between processes too (`hierarchical_median`)")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    set_threads(1)  # torch and BLAS, as every `multipolar` run
    envs = args.envs.split(",")
    ks = [4] if args.quick and args.k == "1,4,16,64" else [int(x) for x in args.k.split(",")]
    pairs_for = lambda env: args.pairs or min(10 if args.quick else 1 << 30, PAIRS.get(env, 20))  # noqa: E731
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    load = lambda: float(open("/proc/loadavg").read().split()[0])  # noqa: E731
    results = {"host": {"cpus": os.cpu_count(), "started": time.strftime("%Y-%m-%d %H:%M"),
                        "load_start": load(), **host_kernels()}, "training": [], "acting": []}
    for env in [] if args.no_training else envs:
        chunk = args.chunk
        for k in ([SB3_DEFAULT] if args.sb3_default else []) + ks:
            if args.repeats == 1:
                row = training_pairs(env, k, pairs_for(env), chunk, log, args.lockstep)
            else:
                row = repeated_training_row(env, k, pairs_for(env), args, log)
            results["training"].append(row)
    for env in [] if args.no_acting else [e for e in envs if e in ("cartpole", "hopper", "lunarlander")]:
        for batch in (1, 1024):
            for k in ks:
                results["acting"].append(acting_pairs(env, k, batch, args.pairs or (20 if args.quick else 60),
                                                      0.05, log))
    results["host"]["load_end"] = load()

    pooled = f" (pairs of {args.repeats} processes pooled; the CI resamples processes, then pairs)" \
        if args.repeats > 1 else ""
    print(f"\ntraining throughput: env steps per CPU second; ratio = plain CPU time / MULTIPOLAR CPU time for the "
          f"same steps,\nmedian over the interleaved pairs with its 95 % bootstrap CI{pooled} "
          f"(load average {results['host']['load_start']:.1f} -> {results['host']['load_end']:.1f}, "
          f"{os.cpu_count()} CPUs)\n{describe_host(results['host'])}")
    print(f"{'env':<13}{'algo':<5}{'method':<12}{'K':>3}{'chunk':>7}{'pairs':>6}{'plain/s':>9}{'this/s':>9}"
          f"{'ratio':>7}{'95% CI':>15}{'goal':>6}  verdict")
    for r in results["training"]:
        goal = f"{r['goal']:.2f}" if r["goal"] else ""
        print(f"{r['env']:<13}{r['algorithm']:<5}{r['method']:<12}{r['K']:>3}{r['chunk']:>7}{r['pairs']:>6}"
              f"{r['plain_steps_per_cpu_s']:>9,.0f}{r['steps_per_cpu_s']:>9,.0f}{r['ratio']:>7.3f}"
              f"{r['ci_low']:>8.3f}-{r['ci_high']:.3f}{goal:>6}  {verdict(r)}")
    for r in results["training"]:
        if "runs" in r:
            print(f"  {r['env']} K={r['K']}, each process: " + ", ".join(
                f"{x['ratio']:.3f} ({x['ci_low']:.3f}-{x['ci_high']:.3f})" for x in r["runs"]))
    if results["acting"]:
        print("\nacting: Target.act actions per CPU second, K sources + policy vs a plain MLP target of the same size"
              "\nthrough the same lean Target.act (ratio), and vs that MLP acting through SB3's predict (ratio SB3,"
              "\nwhich the goal and verdict are on)")
        print(f"{'env':<13}{'K':>3}{'batch':>6}{'MLP/s':>12}{'SB3/s':>12}{'target/s':>12}{'ratio':>7}{'95% CI':>15}"
              f"{'ratio SB3':>10}{'95% CI':>15}{'goal':>6}  verdict")
        for r in results["acting"]:
            goal = f"{r['goal']:.2f}" if r["goal"] else ""
            print(f"{r['env']:<13}{r['K']:>3}{r['batch']:>6}{r['mlp_actions_per_cpu_s']:>12,.0f}"
                  f"{r['sb3_predict_actions_per_cpu_s']:>12,.0f}{r['actions_per_cpu_s']:>12,.0f}"
                  f"{r['ratio']:>7.3f}{r['ci_low']:>8.3f}-{r['ci_high']:.3f}"
                  f"{r['sb3_ratio']:>10.3f}{r['sb3_ci_low']:>8.3f}-{r['sb3_ci_high']:.3f}{goal:>6}  {verdict(r)}")
    if args.json:
        atomic_write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
