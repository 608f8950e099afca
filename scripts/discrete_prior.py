"""How much of a discrete MULTIPOLAR target's decision comes from its sources (F_agg) and how much
from the residual F_aux: the measurement behind docs/method.md's "weak discrete prior".

For each run (a finished multipolar run folder), the target acts deterministically in its own
instance; on the states it visits the script prints, per run: the mean |logit gap| of F_agg and of
F_aux (the gap between the best and the second-best action's logit), how often the argmax of F
agrees with the argmax of F_agg alone, and the range of theta_agg.

    .venv/bin/python scripts/discrete_prior.py runs/table7/cartpole-original/cartpole-multipolar-k4-*

It needs each run's trained weights (policy.safetensors), which the committed results/ folders do
not keep: run it on a local sweep that kept them, e.g. after `RUNS=runs/table7
scripts/reproduce-table7.sh` (the folders the sweep wrote into). The figures in docs/method.md come
from earlier run sets whose folders are gone: the 42 finished MULTIPOLAR runs of the first
original-physics CartPole sweep (targets 8-18, 100K steps, 2026-12-16) and 16 MULTIPOLAR runs of
an Acrobot sweep (targets 8-11, 200K steps).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th

from multipolar_cli.deploy.target import load_target
from multipolar_cli.training.heads import MultipolarHead


def visited_states(target, episodes: int, seed: int, max_steps: int = 2000) -> np.ndarray:
    env = target.family.make(target.params, target.physics)
    states = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        for _ in range(max_steps):
            states.append(obs)
            obs, _, terminated, truncated, _ = env.step(target.act(obs))
            if terminated or truncated:
                break
    env.close()
    return np.asarray(states, dtype=np.float32)


def gap(logits: th.Tensor) -> th.Tensor:
    top2 = logits.topk(2, dim=-1).values
    return top2[:, 0] - top2[:, 1]


def decompose(run: Path, episodes: int, seed: int) -> dict:
    target = load_target(run)
    head = target.policy.action_net
    if not isinstance(head, MultipolarHead) or not head.discrete:
        raise SystemExit(f"{run}: not a discrete MULTIPOLAR run")
    raw = visited_states(target, episodes, seed)
    x = raw
    if target.obs_mean is not None:
        x = ((raw - target.obs_mean) / np.sqrt(target.obs_var + target.obs_epsilon)).clip(
            -target.obs_clip, target.obs_clip).astype(np.float32)
    with th.no_grad():
        a = th.from_numpy(target.bank(raw))
        hs, _ = target.policy.mlp_extractor.forward_actor((th.from_numpy(x), a))
        f_agg, f_aux = head.aggregate(a), head.residual(hs)
        f = f_agg + f_aux
    theta = head.theta_agg.detach().numpy()
    return {"run": run.name, "states": len(raw), "gap_agg": float(gap(f_agg).abs().mean()),
            "gap_aux": float(gap(f_aux).abs().mean()),
            "agg_decides": float((f.argmax(-1) == f_agg.argmax(-1)).float().mean()),
            "theta_min": float(theta.min()), "theta_max": float(theta.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    # a sweep still running leaves unfinished `.partial-*` folders beside the finished ones
    rows = [decompose(r, args.episodes, args.seed) for r in args.runs if ".partial" not in r.name]
    print("| run | states | mean F_agg gap | mean F_aux gap | argmax F = argmax F_agg | theta_agg range |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['run']} | {r['states']} | {r['gap_agg']:.2f} | {r['gap_aux']:.2f} | {r['agg_decides']:.0%} | "
              f"{r['theta_min']:.2f} .. {r['theta_max']:.2f} |")
    if len(rows) > 1:
        print(f"| mean of {len(rows)} | | {np.mean([r['gap_agg'] for r in rows]):.2f} | "
              f"{np.mean([r['gap_aux'] for r in rows]):.2f} | {np.mean([r['agg_decides'] for r in rows]):.0%} | |")


if __name__ == "__main__":
    main()
