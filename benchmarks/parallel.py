"""Runs per hour of `multipolar transfer -j 2` against `-j 1` on this machine, side by side.

    .venv/bin/python benchmarks/parallel.py                  # 4 CartPole runs of 40K steps, twice each way
    .venv/bin/python benchmarks/parallel.py --runs 6 --timesteps 20000 --reps 1

The same plan of runs (targets x seeds, shipped CartPole sources) is timed as the real command,
alternating -j 1 and -j 2 so that machine drift hits both alike; each worker uses one torch thread.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from multipolar_cli.zoo import shipped_zoo


def timed_transfer(jobs: int, runs: int, timesteps: int, out: Path) -> float:
    seeds = ",".join(str(s) for s in range(1, runs + 1))
    cmd = [sys.executable, "-m", "multipolar_cli", "transfer", "--instances",
           str(shipped_zoo() / "instances" / "cartpole.json"), "--target", "8",
           "--sources", "cartpole-i0-s1,cartpole-i1-s1,cartpole-i2-s1,cartpole-i3-s1", "--method", "multipolar",
           "--timesteps", str(timesteps), "--seed", seeds, "--runs", str(out), "-j", str(jobs), "--overwrite"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--timesteps", type=int, default=40_000)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args(argv)
    walls: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.reps):
            for jobs in (1, 2):
                walls[jobs].append(timed_transfer(jobs, args.runs, args.timesteps, Path(tmp) / f"j{jobs}"))
                print(f"rep {rep} -j {jobs}: {walls[jobs][-1]:.1f} s for {args.runs} runs", file=sys.stderr)
    per_hour = {j: args.runs * 3600 / statistics.median(w) for j, w in walls.items()}
    result = {"runs": args.runs, "timesteps": args.timesteps, "wall_s": walls,
              "runs_per_hour": per_hour, "speedup": per_hour[2] / per_hour[1]}
    print(f"-j 1: {per_hour[1]:.0f} runs/hour, -j 2: {per_hour[2]:.0f} runs/hour, "
          f"speedup {result['speedup']:.2f}x ({args.runs} CartPole runs of {args.timesteps:,} steps, "
          f"median of {args.reps})")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
