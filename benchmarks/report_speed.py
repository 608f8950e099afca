"""`multipolar report` over many synthetic runs: wall time of the real command, and its parts.

    .venv/bin/python benchmarks/report_speed.py               # 10,000 runs, 10,000 resamples
    .venv/bin/python benchmarks/report_speed.py --runs 2000 --episodes 500

Synthetic run folders (config.json, episodes.csv + .safetensors, status.json) are written once to a temp folder;
then the command runs as a user would run it (`python -m multipolar_cli report DIR --at 50000`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_runs(root: Path, n_runs: int, episodes: int, seed: int = 0) -> None:
    """Run folders as `multipolar transfer` writes them (its own episode writer), with random returns."""
    from multipolar_cli.training.callbacks import EpisodeLog
    from multipolar_cli.training.jobs import write_episodes

    rng = np.random.default_rng(seed)
    for i in range(n_runs):
        method, k = ("mlp", 0) if i % 2 else ("multipolar", 4)
        d = root / f"cartpole-{method}-k{k}-i{i}-s1"
        d.mkdir(parents=True)
        cfg = {"name": d.name, "env": "cartpole", "method": method, "k": k, "seed": 1, "target": {"id": i},
               "timesteps": 100_000}
        (d / "config.json").write_text(json.dumps(cfg))
        log = EpisodeLog()
        t = np.sort(rng.integers(1, 100_000, size=episodes))
        log.rows = [(int(a), j % 8, float(b), int(abs(b))) for j, (a, b) in enumerate(zip(t, rng.normal(100, 20, episodes)))]
        write_episodes(d, log, cfg, trained_steps=100_000)
        # written last, as run_transfer does; `report` counts a run only if its files agree with it
        (d / "status.json").write_text(json.dumps({"status": "done", "timesteps": 100_000, "episodes": episodes}))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--episodes", type=int, default=200, help="training episodes per synthetic run")
    ap.add_argument("--resamples", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from multipolar_cli.report.runs import load_runs
    from multipolar_cli.report.stats import summarize

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_runs(root, args.runs, args.episodes)
        print(f"wrote {args.runs:,} synthetic runs in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        cmd = [sys.executable, "-m", "multipolar_cli", "report", str(root), "--at", "50000", "--format", "json",
               "--resamples", str(args.resamples)]
        walls, loads, stats = [], [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            walls.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            runs = load_runs(root)
            loads.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            summarize(runs, [50_000], n_resamples=args.resamples)
            stats.append(time.perf_counter() - t0)
        rows = json.loads(out)
    result = {"runs": args.runs, "episodes_per_run": args.episodes, "resamples": args.resamples,
              "command_s": min(walls), "load_s": min(loads), "statistics_s": min(stats),
              "groups": [(r["method"], r["n_runs"]) for r in rows]}
    print(f"multipolar report, {args.runs:,} runs x {args.resamples:,} resamples: {min(walls):.2f} s wall "
          f"(best of {args.repeat}); reading runs {min(loads):.2f} s, metric + bootstrap {min(stats):.2f} s")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
