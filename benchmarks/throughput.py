"""Throughput of MULTIPOLAR against plain SB3 PPO, measured side by side in one run.

    .venv/bin/python benchmarks/throughput.py                 # CartPole and Hopper, K = 1, 4, 16, 64
    .venv/bin/python benchmarks/throughput.py --envs cartpole --reps 3 --json out.json

Runs alternate (plain, K=1, K=4, ..., the order rotating every repetition) so that machine drift
hits all of them alike; each ratio is taken within a repetition, then the median over repetitions.
Every run uses the env's paper preset, identical for plain PPO (`MlpPolicy`) and MULTIPOLAR
(`multipolar transfer`'s own code path), one torch thread. Both use the optimizer setting every
`multipolar` run uses (Adam's multi-tensor update, bitwise the same as SB3's default); one more row,
"sb3-default", is plain PPO with SB3's own default optimizer, to show what that setting buys.
Source policies are random MLPs of the zoo's architecture, with observation statistics where the
env's preset normalises (as the zoo's): speed does not depend on their skill.
Also measured: inference of a trained target alone (sources + policy, deterministic action from a
raw observation) against one MLP of the same size, for a batch of 1 and of 1024.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from multipolar_cli.training.config import resolve
from multipolar_cli.envs import get_family
from multipolar_cli.training.runner import set_threads
from multipolar_cli.zoo.sources import SourceActor, SourceBank
from multipolar_cli.deploy.target import Target
from multipolar_cli.training.jobs import build_model, make_venv

STEPS = {"cartpole": 20_480, "acrobot": 16_384, "hopper": 16_384, "ant": 16_384, "pendulum-swingup": 32_768,
         "lunarlander": 2_000}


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
    env = family.make({p.name: (p.low + p.high) / 2 for p in family.params})
    obs_dim = env.observation_space.shape[0]
    stats = cfg.normalize_obs  # like the zoo's sources: observation statistics only where the preset normalises
    if hasattr(env.action_space, "n"):
        return SourceBank(random_sources(k, obs_dim, int(env.action_space.n), cfg.net_arch, cfg.activation, "argmax",
                                         obs_stats=stats))
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    output = "tanh" if cfg.algorithm == "sac" else "clip"
    return SourceBank(random_sources(k, obs_dim, len(low), cfg.net_arch, cfg.activation, output, low, high,
                                     obs_stats=stats))


SB3_DEFAULT = -1  # plain PPO exactly as SB3 ships it (its default optimizer settings)


def train_speed(family_name: str, k: int, steps: int) -> float:
    """Env steps per second of one training run (model built outside the timed part)."""
    family = get_family(family_name)
    cfg = resolve(family, timesteps=steps)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    bank = sources_for(family_name, k) if k > 0 else None
    venv = make_venv(family, params, cfg, seed=0, bank=bank)
    if k == SB3_DEFAULT:
        model = sb3_as_shipped(cfg, venv)
    else:
        model = build_model(cfg, venv, seed=0, method="multipolar" if k else "mlp")
    t0 = time.perf_counter()
    model.learn(steps)
    elapsed = time.perf_counter() - t0
    venv.close()
    return model.num_timesteps / elapsed


def sb3_as_shipped(cfg, venv):
    """SB3's PPO/SAC with MlpPolicy and nothing of ours: the preset's hyperparameters, SB3's defaults."""
    from stable_baselines3 import PPO, SAC

    from multipolar_cli.training.config import ACTIVATIONS

    algo = PPO if cfg.algorithm == "ppo" else SAC
    return algo("MlpPolicy", venv, seed=0, device="cpu", verbose=0, **cfg.sb3_kwargs(),
                policy_kwargs={"net_arch": list(cfg.net_arch), "activation_fn": ACTIVATIONS[cfg.activation]})


def inference_speed(family_name: str, k: int, batch: int, seconds: float = 1.0) -> float:
    """Deterministic actions per second from raw observations, as a loaded target gives them
    (`Target.act`: its normalisation, the sources (k > 0), the policy), or one MLP (k = 0)."""
    family = get_family(family_name)
    cfg = resolve(family, timesteps=1000).model_copy(update={"n_envs": 1})
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    bank = sources_for(family_name, k) if k else None
    venv = make_venv(family, params, cfg, seed=0, bank=bank)
    model = build_model(cfg, venv, seed=0, method="multipolar" if k else "mlp")
    obs_dim = venv.observation_space["obs"].shape[0] if k else venv.observation_space.shape[0]
    stats = (np.zeros(obs_dim), np.ones(obs_dim)) if cfg.normalize_obs else (None, None)
    target = Target(family, {}, model.policy, bank, *stats)
    raw = np.random.default_rng(0).normal(size=(batch, obs_dim)).astype(np.float32)
    target.act(raw)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        target.act(raw)
        n += 1
    return n * batch / (time.perf_counter() - t0)


def name(k: int) -> str:
    return "sb3-default" if k == SB3_DEFAULT else "mlp" if k == 0 else "multipolar"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default="cartpole,hopper")
    ap.add_argument("--k", default="1,4,16,64")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--steps", type=int, default=None, help="env steps per run (default per env)")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    set_threads(1)  # torch and BLAS, as every `multipolar` run
    ks = [int(x) for x in args.k.split(",")]
    results = {"training": [], "inference": []}
    for env in args.envs.split(","):
        steps = args.steps or STEPS[env]
        configs = [SB3_DEFAULT, 0, *ks]
        speeds: dict[int, list[float]] = {k: [] for k in configs}
        for rep in range(args.reps):
            # the order rotates every repetition, so no configuration always runs first or last
            for k in configs[rep % len(configs):] + configs[:rep % len(configs)]:
                speeds[k].append(train_speed(env, k, steps))
                print(f"{env} rep {rep} {name(k)}: {speeds[k][-1]:,.0f} steps/s", file=sys.stderr)
        for k, v in speeds.items():
            # ratio per repetition (runs minutes apart, not a whole benchmark apart), then the median
            ratios = [x / b for x, b in zip(v, speeds[0])]
            results["training"].append({"env": env, "K": max(k, 0), "method": name(k),
                                        "steps_per_s": statistics.median(v), "ratio": statistics.median(ratios),
                                        "ratio_min": min(ratios), "ratio_max": max(ratios),
                                        "runs": [round(x, 1) for x in v]})
        for batch in (1, 1024):
            mlp = inference_speed(env, 0, batch)
            for k in ks:
                v = inference_speed(env, k, batch)
                results["inference"].append({"env": env, "K": k, "batch": batch, "actions_per_s": v,
                                             "mlp_actions_per_s": mlp, "ratio": v / mlp})

    print("\ntraining throughput (env steps/s, median of runs; ratio = this / plain PPO in the same")
    print("repetition, median and range over repetitions). mlp = plain SB3 PPO MlpPolicy with the optimizer")
    print("setting of every multipolar run, the reference; sb3-default = the same with SB3's default optimizer")
    print(f"{'env':<18}{'method':<14}{'K':>4}{'steps/s':>12}{'ratio':>8}{'range':>16}")
    for r in results["training"]:
        print(f"{r['env']:<18}{r['method']:<14}{r['K']:>4}{r['steps_per_s']:>12,.0f}{r['ratio']:>8.3f}"
              f"{r['ratio_min']:>8.3f}-{r['ratio_max']:.3f}")
    print("\ninference of a trained target (sources + policy) vs one MLP of the same size (actions/s)")
    print(f"{'env':<18}{'K':>4}{'batch':>7}{'target':>14}{'MLP':>14}{'ratio':>8}")
    for r in results["inference"]:
        print(f"{r['env']:<18}{r['K']:>4}{r['batch']:>7}{r['actions_per_s']:>14,.0f}{r['mlp_actions_per_s']:>14,.0f}"
              f"{r['ratio']:>8.3f}")
    print("\n" + json.dumps(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
