"""Does a transfer method's gain over `mlp` follow what its sources can do on the target?

For every (target, source set) of a sweep over a discrete env, the script rolls out on the target
instance (in its recorded physics) the greedy form of the policy an untrained MULTIPOLAR starts
from: with theta_agg = 1 and F_aux = 0 its logits are the mean of the sources' one-hot actions, and
acting greedily on them is a majority vote of the sources (ties broken at random, seeded; the
untrained policy itself samples from softmax(vote), whose logit gap is at most 1, so it is weaker).
It records that vote's mean return, how often the sources are unanimous on the states it visits,
and each single source's return. Then it pairs each method's run with the `mlp` run of the same
env, physics, target and seed, averages the gain over seeds per (target, source set), and prints
per env and method the rank correlation (Spearman) of that gain with the vote's and the best
source's return, and the mean gain where the vote is below and at or above its median. The
p-values treat the source sets as independent; the two sets of a target share its `mlp` runs.

With `--final`, run folders that still hold their trained weights (`policy.safetensors`: the
folders a sweep wrote on this machine, not the committed results/ copies) are also evaluated
deterministically at the end of training, and the final gap to `mlp` is split the same way.

Only config.json and the episodes are needed otherwise (the committed results/ folders suffice).
The sources are read from `--zoo` (default: the shipped zoo), and each must have the content hash
the run recorded.

    .venv/bin/python scripts/prior_vs_gain.py results/table7/cartpole --at 50000
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

from multipolar_cli.deploy.evaluate import episode_returns, source_policy
from multipolar_cli.envs import get_family
from multipolar_cli.report.runs import load_runs
from multipolar_cli.report.stats import score_at
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.zoo.store import Zoo, shipped_zoo


def source_set_profile(family, target: dict, ids: list[str], zoo: Zoo, episodes: int, seed: int) -> dict:
    actors = [zoo.load(i).actor for i in ids]
    bank = SourceBank(actors)
    rng = np.random.default_rng(seed)
    params, physics = target["params"], target.get("physics", "correct")
    states: list[np.ndarray] = []

    def vote(obs):  # argmax of the mean one-hot action, a tie broken at random
        states.append(obs)
        counts = bank(np.asarray(obs, np.float32)[None])[0].sum(0)
        best = np.flatnonzero(counts == counts.max())
        return int(best[0] if len(best) == 1 else rng.choice(best))

    vote_return = float(np.mean(episode_returns(family, params, vote, episodes, seed, physics)))
    counts = bank(np.asarray(states, np.float32)).sum(1)  # (states, D) votes
    single = [float(np.mean(episode_returns(family, params, source_policy(a), episodes, seed, physics)))
              for a in actors]
    return {"vote_return": vote_return, "unanimous": float(np.mean(counts.max(1) == len(ids))),
            "best_source": max(single), "mean_source": float(np.mean(single))}


def final_return(run_dir: Path, episodes: int, seed: int) -> float:
    from multipolar_cli.deploy.target import load_target

    target = load_target(run_dir)
    return float(np.mean(episode_returns(target.family, target.params, target.act, episodes, seed, target.physics)))


def rho(x: list[float], y: list[float]) -> str:
    if len(set(x)) < 2 or len(x) < 3:  # e.g. one source (RPL) is always unanimous
        return "—"
    r, p = stats.spearmanr(x, y)
    return f"{r:+.2f} ({p:.3f})"


def split(gains: list[float], votes: list[float]) -> str:
    g, v = np.asarray(gains), np.asarray(votes)
    lo, hi = g[v < np.median(v)], g[v >= np.median(v)]
    fmt = lambda a: f"{a.mean():+.1f} (n={len(a)})" if len(a) else "—"  # noqa: E731
    return f"{fmt(lo)} | {fmt(hi)}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path)
    ap.add_argument("--at", type=int, required=True, help="the budget the gain is scored at")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--zoo", type=Path, default=None, help="where the sources are (default: the shipped zoo)")
    ap.add_argument("--final", action="store_true", help="also the deterministic return after training "
                    "(run folders with their weights only)")
    ap.add_argument("--json", type=Path, default=None, help="also write every run's row to this file")
    args = ap.parse_args()
    runs = load_runs(args.runs)
    zoo = Zoo(args.zoo or shipped_zoo())
    folders = {}
    for p in args.runs.rglob("config.json"):
        if ".partial" not in p.parent.name:
            folders[json.loads(p.read_text())["name"]] = p.parent
    cell = lambda r: (r.env, r.physics, r.design, r.target, r.seed)  # noqa: E731
    mlp = {cell(r): r for r in runs if r.method == "mlp"}
    finals: dict[str, float] = {}

    def final(r) -> float:
        if r.name not in finals:
            d = folders[r.name]
            finals[r.name] = final_return(d, args.episodes, args.seed) if (d / "policy.safetensors").is_file() \
                else math.nan
        return finals[r.name]

    profiles: dict[tuple, dict] = {}
    rows, skipped = [], defaultdict(int)
    for r in sorted(runs, key=lambda r: r.name):
        if r.method == "mlp":
            continue
        base = mlp.get(cell(r))
        gain = score_at(r, args.at) - score_at(base, args.at) if base is not None else math.nan
        if base is None or not math.isfinite(gain):
            skipped["no mlp run on its target and seed" if base is None else f"no score at {args.at:,}"] += 1
            continue
        cfg = json.loads((folders[r.name] / "config.json").read_text())
        ids = [s["id"] for s in cfg["sources"]]
        for s in cfg["sources"]:
            if zoo.load(s["id"]).meta.content_hash != s["content_hash"]:
                raise SystemExit(f"{r.name}: source {s['id']} in {zoo.root} is not the one the run was trained with")
        key = (r.env, r.physics, r.target, tuple(sorted(ids)))
        if key not in profiles:
            profiles[key] = source_set_profile(get_family(r.env), cfg["target"], ids, zoo, args.episodes, args.seed)
        row = {"run": r.name, "env": r.env, "physics": r.physics, "method": r.method, "target": r.target,
               "seed": r.seed, "sources": ids, "gain": gain, **profiles[key]}
        if args.final:
            row["final_gain"] = final(r) - final(base)
        rows.append(row)
    for why, n in skipped.items():
        print(f"skipped {n} run(s): {why}")
    for env, physics in sorted({(r["env"], r["physics"]) for r in rows}):
        print(f"\n{env} ({physics} physics): gain over mlp at {args.at:,} steps, averaged over seeds per "
              f"(target, source set), against the sources on the target ({args.episodes} episodes each); "
              f"Spearman rho (p)")
        cols = "| method | source sets | rho vote return | rho best source | gain, vote below median | " \
               "gain, vote at or above median |"
        print(cols + (" final gap, vote below | final gap, at or above |" if args.final else ""))
        print("|---" * (cols.count("|") - 1 + 2 * args.final) + "|")
        for method in sorted({r["method"] for r in rows if (r["env"], r["physics"]) == (env, physics)}):
            sets = defaultdict(list)
            for r in rows:
                if (r["env"], r["physics"], r["method"]) == (env, physics, method):
                    sets[(r["target"], tuple(sorted(r["sources"])))].append(r)
            per = [(np.mean([r["gain"] for r in rs]), rs[0]) for rs in sets.values()]
            gains, votes = [g for g, _ in per], [p["vote_return"] for _, p in per]
            line = (f"| {method} | {len(per)} | {rho(votes, gains)} | {rho([p['best_source'] for _, p in per], gains)} | "
                    f"{split(gains, votes)} |")
            if args.final:
                fin = [([r["final_gain"] for r in rs if math.isfinite(r["final_gain"])], rs[0]["vote_return"])
                       for rs in sets.values()]
                fin = [(float(np.mean(g)), v) for g, v in fin if g]  # sets whose runs kept their weights
                line += f" {split([g for g, _ in fin], [v for _, v in fin])} |" if fin else " — | — |"
            print(line)
        for label, n_sources in (("source sets", lambda n: n > 1), ("single sources (RPL)", lambda n: n == 1)):
            sets = [v for k, v in profiles.items() if k[:2] == (env, physics) and n_sources(len(k[3]))]
            if sets:
                votes = [p["vote_return"] for p in sets]
                print(f"{len(sets)} (target, {label}): vote return median {np.median(votes):.0f} "
                      f"(range {min(votes):.0f}-{max(votes):.0f}), best single source median "
                      f"{np.median([p['best_source'] for p in sets]):.0f}, sources unanimous on "
                      f"{np.mean([p['unanimous'] for p in sets]):.0%} of the vote's states")
    if args.json:  # written whole, then renamed into place
        tmp = args.json.with_name(f".{args.json.name}.partial")
        tmp.write_text(json.dumps(rows, indent=1))
        tmp.replace(args.json)


if __name__ == "__main__":
    main()
