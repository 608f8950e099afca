"""Throughput of MULTIPOLAR against plain SB3 PPO/SAC: CPU time, interleaved pairs, a CI on the ratio.

    .venv/bin/python benchmarks/throughput.py --quick --envs cartpole   # a first look (~1 min)
    .venv/bin/python benchmarks/throughput.py --quick                   # all four envs, K = 4 (~20 min)
    .venv/bin/python benchmarks/throughput.py                           # K = 1, 4, 16, 64, PAIRS (hours)
    .venv/bin/python benchmarks/throughput.py --envs cartpole --k 4,16,64 --json out.json

Measurement. For each env and K, a plain model and a MULTIPOLAR model are built in this process
and both warmed up; then they train in alternating chunks (A B B A A B ...: each pair's order
flips, so drift within a pair cancels), each chunk a whole number of rollouts + updates (PPO) or
of env steps with their gradient steps (SAC), continuing the same run (`learn(...,
reset_num_timesteps=False)`), so both stay at the same point of training. A chunk's cost is the
CPU time of this process (`time.process_time`, one torch and BLAS thread) inside the training loop
(`collect_rollouts` + `train`): time spent waiting for a CPU on a loaded host is not counted, which
wall time would. Chunks are short (CartPole: one 256-step rollout and its update) and pairs many (120):
a loaded host's noise is then paired out and averaged down rather than resolved by long chunks. The ratio of a pair is
plain CPU time / MULTIPOLAR CPU time for the same env steps (a throughput ratio); the table gives
the median over pairs with a 95 % bootstrap CI (scipy, percentile, pairs resampled).

The reference is plain SB3 PPO/SAC with SB3's own `MlpPolicy`, the env's preset hyperparameters
and the optimizer setting every `multipolar` run uses (`training.jobs.build_model(method="mlp")`);
MULTIPOLAR is `build_model(method="multipolar")` over a `SourceActions` env, as `multipolar
transfer` builds it. Source policies are random MLPs of the zoo's architecture, with observation
statistics where the env's preset normalises (as the zoo's): speed does not depend on their skill.
`--sb3-default` adds plain PPO/SAC with SB3's own default optimizer settings against the reference.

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
import time

import numpy as np

from multipolar_cli.deploy.target import Target
from multipolar_cli.envs import get_family
from multipolar_cli.training.config import resolve
from multipolar_cli.training.jobs import build_model, make_venv
from multipolar_cli.training.runner import set_threads
from multipolar_cli.zoo.sources import SourceActor, SourceBank, normalize_obs

ENVS = ("cartpole", "acrobot", "hopper", "lunarlander")
# env steps per timed chunk: one rollout + update (PPO; rounded up to whole rollouts), or 50 SAC steps with
# their gradient steps. Short chunks, many pairs: each pair's two chunks run close in time, so the pair ratio
# sees the same host speed, and the CI on the median narrows with the number of pairs. This host's speed
# drifts over seconds: LunarLander with 250-step chunks (2.5 s) and 40 pairs gave +-3 points, with 50-step
# chunks and 150 pairs +-1.5; CartPole with 120 pairs +-1. Hopper's rollout is 16,384 steps (~15 s).
CHUNK = {"cartpole": 256, "acrobot": 4096, "hopper": 16384, "ant": 2048, "pendulum-swingup": 16384,
         "lunarlander": 50}
PAIRS = {"cartpole": 120, "acrobot": 60, "hopper": 20, "lunarlander": 150}  # default pairs per row (else 60)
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


def training_pairs(env: str, k: int, pairs: int, chunk: int | None, log) -> dict:
    """Interleaved CPU-timed chunks of a plain model and a MULTIPOLAR (or SB3-default) one."""
    (ref, chunk, warm), (other, _, _) = make_model(env, 0, chunk), make_model(env, k, chunk)
    for m in (ref, other):
        m.learn(warm, reset_num_timesteps=False)
    clocks = {id(m): LoopClock(m) for m in (ref, other)}
    t_ref, t_other = [], []
    for i in range(pairs):
        order = [(ref, t_ref), (other, t_other)]
        for model, times in (order if i % 2 == 0 else order[::-1]):
            times.append(clocks[id(model)].run(lambda: model.learn(chunk, reset_num_timesteps=False)))
        log(f"{env} K={k} pair {i}: plain {chunk / t_ref[-1]:,.0f}, other {chunk / t_other[-1]:,.0f} steps/s (CPU), "
            f"ratio {t_ref[-1] / t_other[-1]:.3f}")
    for m in (ref, other):
        m.env.close()
    ratios = [a / b for a, b in zip(t_ref, t_other)]
    med, lo, hi = bootstrap_median(ratios)
    return {"env": env, "algorithm": resolve(get_family(env)).algorithm,
            "method": "sb3-default" if k == SB3_DEFAULT else "multipolar", "K": max(k, 0), "chunk": chunk,
            "plain_steps_per_cpu_s": chunk / float(np.median(t_ref)),
            "steps_per_cpu_s": chunk / float(np.median(t_other)),
            "ratio": med, "ci_low": lo, "ci_high": hi, "goal": GOALS.get(k) if k > 0 else None,
            "pairs": pairs, "ratios": [round(r, 4) for r in ratios]}


def make_target(env: str, k: int) -> tuple[Target, int]:
    """An untrained target (sources + policy, or one MLP for k = 0) as `load_target` builds it."""
    family = get_family(env)
    cfg = resolve(family).model_copy(update={"n_envs": 1})
    bank = sources_for(env, k) if k else None
    venv = make_venv(family, mid_params(family), cfg, seed=0, bank=bank)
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
                    "PAIRS; quick 20)")
    ap.add_argument("--chunk", type=int, default=None, help="env steps per timed chunk (default per env)")
    ap.add_argument("--quick", action="store_true", help="a first look: K = 4 (unless --k), 20 pairs")
    ap.add_argument("--sb3-default", action="store_true", help="also SB3 as shipped against the reference")
    ap.add_argument("--no-training", action="store_true")
    ap.add_argument("--no-acting", action="store_true")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    set_threads(1)  # torch and BLAS, as every `multipolar` run
    envs = args.envs.split(",")
    ks = [4] if args.quick and args.k == "1,4,16,64" else [int(x) for x in args.k.split(",")]
    pairs_for = lambda env: args.pairs or (20 if args.quick else PAIRS.get(env, 60))  # noqa: E731
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    load = lambda: float(open("/proc/loadavg").read().split()[0])  # noqa: E731
    results = {"host": {"cpus": os.cpu_count(), "started": time.strftime("%Y-%m-%d %H:%M"),
                        "load_start": load()}, "training": [], "acting": []}
    for env in [] if args.no_training else envs:
        chunk = args.chunk
        for k in ([SB3_DEFAULT] if args.sb3_default else []) + ks:
            results["training"].append(training_pairs(env, k, pairs_for(env), chunk, log))
    for env in [] if args.no_acting else [e for e in envs if e in ("cartpole", "hopper", "lunarlander")]:
        for batch in (1, 1024):
            for k in ks:
                results["acting"].append(acting_pairs(env, k, batch, args.pairs or (20 if args.quick else 60),
                                                      0.05, log))
    results["host"]["load_end"] = load()

    print(f"\ntraining throughput: env steps per CPU second; ratio = plain CPU time / MULTIPOLAR CPU time for the "
          f"same steps,\nmedian over the interleaved pairs with its 95 % bootstrap CI "
          f"(load average {results['host']['load_start']:.1f} -> {results['host']['load_end']:.1f}, "
          f"{os.cpu_count()} CPUs)")
    print(f"{'env':<13}{'algo':<5}{'method':<12}{'K':>3}{'chunk':>7}{'pairs':>6}{'plain/s':>9}{'this/s':>9}"
          f"{'ratio':>7}{'95% CI':>15}{'goal':>6}  verdict")
    for r in results["training"]:
        goal = f"{r['goal']:.2f}" if r["goal"] else ""
        print(f"{r['env']:<13}{r['algorithm']:<5}{r['method']:<12}{r['K']:>3}{r['chunk']:>7}{r['pairs']:>6}"
              f"{r['plain_steps_per_cpu_s']:>9,.0f}{r['steps_per_cpu_s']:>9,.0f}{r['ratio']:>7.3f}"
              f"{r['ci_low']:>8.3f}-{r['ci_high']:.3f}{goal:>6}  {verdict(r)}")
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
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
