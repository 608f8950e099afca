"""Runs per hour of `multipolar transfer -j 2` against `-j 1` on this machine, side by side.

    .venv/bin/python benchmarks/parallel.py                  # 4 CartPole runs of 40K steps, twice each way
    .venv/bin/python benchmarks/parallel.py --runs 6 --timesteps 20000 --reps 1

The same plan of runs (targets x seeds, shipped CartPole sources) is timed as the real command,
alternating -j 1 and -j 2 so that machine drift hits both alike; each worker uses one torch thread.
A third way, two independent `-j 1` commands side by side with half the runs each, is the ceiling
any runner could reach on this machine; the CPU time the hypervisor stole from us (/proc/stat) during
each way says how much of the two cores the machine really gave.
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

from multipolar_cli.zoo.store import shipped_zoo


def transfer_cmd(jobs: int, seeds: range, timesteps: int, out: Path) -> list[str]:
    return [sys.executable, "-m", "multipolar_cli", "transfer", "--instances",
            str(shipped_zoo() / "instances" / "cartpole.json"), "--target", "8",
            "--sources", "cartpole-i0-s1,cartpole-i1-s1,cartpole-i2-s1,cartpole-i3-s1", "--method", "multipolar",
            "--timesteps", str(timesteps), "--seed", ",".join(map(str, seeds)), "--runs", str(out),
            "-j", str(jobs), "--overwrite"]


def cpu_ticks() -> tuple[int, int]:
    """(all, stolen) CPU ticks since boot, from the aggregate line of /proc/stat (Linux)."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    return sum(fields[:8]), fields[7] if len(fields) > 7 else 0


def timed(way: str, runs: int, timesteps: int, out: Path) -> tuple[float, float]:
    """(wall seconds, share of CPU time stolen) for one way of running the plan."""
    (a0, s0), t0 = cpu_ticks(), time.perf_counter()
    if way == "independent":  # two -j 1 commands side by side, half the runs each
        half = (runs + 1) // 2
        procs = [subprocess.Popen(transfer_cmd(1, seeds, timesteps, out / str(i)), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
                 for i, seeds in enumerate((range(1, half + 1), range(half + 1, runs + 1)))]
        if any(p.wait() for p in procs):
            raise RuntimeError("a transfer failed")
    else:
        subprocess.run(transfer_cmd(int(way[-1]), range(1, runs + 1), timesteps, out), check=True,
                       capture_output=True)
    wall = time.perf_counter() - t0
    a1, s1 = cpu_ticks()
    return wall, (s1 - s0) / max(1, a1 - a0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--timesteps", type=int, default=40_000)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args(argv)
    ways = ("-j 1", "-j 2", "independent")
    walls: dict[str, list[float]] = {w: [] for w in ways}
    steal: dict[str, list[float]] = {w: [] for w in ways}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.reps):
            for way in ways:
                wall, stolen = timed(way, args.runs, args.timesteps, Path(tmp) / way.replace(" ", ""))
                walls[way].append(wall)
                steal[way].append(stolen)
                print(f"rep {rep} {way}: {wall:.1f} s for {args.runs} runs, {stolen:.1%} of CPU time stolen",
                      file=sys.stderr)
    per_hour = {w: args.runs * 3600 / statistics.median(v) for w, v in walls.items()}
    result = {"runs": args.runs, "timesteps": args.timesteps, "wall_s": walls, "stolen_cpu_share": steal,
              "runs_per_hour": per_hour, "speedup": per_hour["-j 2"] / per_hour["-j 1"],
              "ceiling": per_hour["independent"] / per_hour["-j 1"]}
    print(f"-j 1: {per_hour['-j 1']:.0f} runs/hour, -j 2: {per_hour['-j 2']:.0f} runs/hour, "
          f"speedup {result['speedup']:.2f}x; two independent -j 1 commands side by side: "
          f"{result['ceiling']:.2f}x ({args.runs} CartPole runs of {args.timesteps:,} steps, median of {args.reps}; "
          f"CPU time stolen by the hypervisor with both cores busy: "
          f"{statistics.median(steal['-j 2'] + steal['independent']):.1%})")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
