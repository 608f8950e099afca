"""Does a transfer method's gain over `mlp` follow what its sources can do on the target?

For every (target, source set) of a sweep over a discrete env, the script rolls out on the target
instance (in its recorded physics) the policy an untrained MULTIPOLAR starts from: theta_agg = 1,
F_aux = 0, so the logits are the mean of the sources' one-hot actions, and acting greedily is a
majority vote of the sources (ties broken at random, seeded). It records that vote's mean return
and how often the sources are unanimous on the states it visits, and the best single source's
return. Then it pairs each method's run with the `mlp` run of the same target and seed and prints,
per method, the rank correlation (Spearman) of the gain with each of those, and the mean gain when
the vote is good and when it is poor. Only config.json and the episodes are read from the runs (the
committed results/ folders suffice); the sources come from the zoo the runs name.

    .venv/bin/python scripts/prior_vs_gain.py results/table7/cartpole --at 50000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats

from multipolar_cli.envs import get_family
from multipolar_cli.report.runs import load_runs
from multipolar_cli.report.stats import score_at
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.zoo.store import Zoo, shipped_zoo


def rollouts(env, act, episodes: int, seed: int) -> tuple[float, list[np.ndarray]]:
    returns, states = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        total, done = 0.0, False
        while not done:
            states.append(obs)
            obs, r, terminated, truncated, _ = env.step(act(obs))
            total += float(r)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), states


def source_set_profile(family, target: dict, ids: list[str], zoo: Zoo, episodes: int, seed: int) -> dict:
    bank = SourceBank([zoo.load(i).actor for i in ids])
    rng = np.random.default_rng(seed)
    env = family.make(target["params"], target.get("physics", "correct"))

    def vote(obs):  # argmax of the mean one-hot action, a tie broken at random
        counts = bank(np.asarray(obs, np.float32)[None])[0].sum(0)
        best = np.flatnonzero(counts == counts.max())
        return int(best[0] if len(best) == 1 else rng.choice(best))

    vote_return, states = rollouts(env, vote, episodes, seed)
    counts = bank(np.asarray(states, np.float32)).sum(1)  # (states, D) votes
    unanimous = float(np.mean(counts.max(1) == len(ids)))
    single = []
    for k in range(len(ids)):
        single.append(rollouts(env, lambda o, k=k: int(bank(np.asarray(o, np.float32)[None])[0, k].argmax()),
                               episodes, seed)[0])
    env.close()
    return {"vote_return": vote_return, "unanimous": unanimous, "best_source": max(single),
            "mean_source": float(np.mean(single))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path)
    ap.add_argument("--at", type=int, required=True, help="the budget the gain is scored at")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--zoo", type=Path, default=None, help="where the sources are (default: the shipped zoo)")
    ap.add_argument("--json", type=Path, default=None, help="also write every cell to this file")
    args = ap.parse_args()
    runs = load_runs(args.runs)
    zoo = Zoo(args.zoo or shipped_zoo())
    mlp = {(r.target, r.seed): score_at(r, args.at) for r in runs if r.method == "mlp"}
    configs = {p.parent.name: p for p in args.runs.rglob("config.json") if ".partial" not in p.parent.name}
    profiles: dict[tuple, dict] = {}
    cells = []
    for r in sorted(runs, key=lambda r: r.name):
        if r.method == "mlp" or (r.target, r.seed) not in mlp:
            continue
        cfg = json.loads(configs[r.name].read_text())
        ids = [s["id"] for s in cfg["sources"]]
        key = (r.target, tuple(sorted(ids)))
        if key not in profiles:
            profiles[key] = source_set_profile(get_family(r.env), cfg["target"], ids, zoo, args.episodes, args.seed)
        cells.append({"run": r.name, "method": r.method, "target": r.target, "seed": r.seed, "sources": ids,
                      "gain": score_at(r, args.at) - mlp[(r.target, r.seed)], **profiles[key]})
    print(f"gain over mlp at {args.at:,} steps against the sources' profile on the target "
          f"({args.episodes} episodes each); Spearman rho (p)")
    print("| method | cells | rho vote return | rho unanimous | rho best source | gain, vote below median | "
          "gain, vote above median |")
    print("|---|---|---|---|---|---|---|")
    for method in sorted({c["method"] for c in cells}):
        cs = [c for c in cells if c["method"] == method]
        g = np.array([c["gain"] for c in cs])
        cols = []
        for key in ("vote_return", "unanimous", "best_source"):
            x = [c[key] for c in cs]
            if len(set(x)) < 2:  # e.g. one source (RPL) is always unanimous
                cols.append("—")
                continue
            rho, p = stats.spearmanr(x, g)
            cols.append(f"{rho:+.2f} ({p:.3f})")
        v = np.array([c["vote_return"] for c in cs])
        lo, hi = g[v <= np.median(v)], g[v > np.median(v)]
        print(f"| {method} | {len(cs)} | {' | '.join(cols)} | {lo.mean():+.1f} (n={len(lo)}) | "
              f"{hi.mean():+.1f} (n={len(hi)}) |")
    for label, sets in (("source sets", [v for k, v in profiles.items() if len(k[1]) > 1]),
                        ("single sources (RPL)", [v for k, v in profiles.items() if len(k[1]) == 1])):
        if sets:
            votes = [s["vote_return"] for s in sets]
            print(f"{len(sets)} (target, {label}): vote return median {np.median(votes):.0f} "
                  f"(range {min(votes):.0f}-{max(votes):.0f}), best single source median "
                  f"{np.median([s['best_source'] for s in sets]):.0f}, sources unanimous on "
                  f"{np.mean([s['unanimous'] for s in sets]):.0%} of the vote's states")
    if args.json:
        args.json.write_text(json.dumps(cells, indent=1))


if __name__ == "__main__":
    main()
