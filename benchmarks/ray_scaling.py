"""Runs per hour with 1 and 2 workers, the local process pool against Ray tasks, side by side.

    .venv/bin/python benchmarks/ray_scaling.py                    # 8 CartPole runs of 10K steps, 3 reps
    .venv/bin/python benchmarks/ray_scaling.py --runs 4 --timesteps 5000 --reps 1

The same plan (`multipolar transfer`, target 8, seeds 1..N, MULTIPOLAR with four shipped sources) is
timed as the real command four ways: `-j 1` and `-j 2` on the local pool, and `--backend ray -j 1` and
`-j 2` against one local Ray instance of 2 CPUs (`ray.init(num_cpus=2)` in a holder process started
once, as a cluster would be: its start-up is reported apart). The ways alternate, their order rotating
every repetition, so that the drift of this shared machine hits all alike. Reported per way: runs per
hour (median and range), CPU seconds per run (every process of the command and, for Ray, of the Ray
instance: workers, raylet, GCS), and the share of CPU time the hypervisor stole (/proc/stat).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from multipolar_cli.zoo.store import shipped_zoo

WAYS = ("local -j 1", "local -j 2", "ray -j 1", "ray -j 2")
TICK = os.sysconf("SC_CLK_TCK")

HOLDER = """
import signal, sys, time, ray
ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))  # exit through atexit: ray.shutdown()
print(ray.get_runtime_context().gcs_address, flush=True)
while True:
    time.sleep(60)
"""


def transfer_cmd(way: str, runs: int, timesteps: int, out: Path, address: str) -> list[str]:
    backend, _, jobs = way.split()
    cmd = [sys.executable, "-m", "multipolar_cli", "transfer", "--instances",
           str(shipped_zoo() / "instances" / "cartpole.json"), "--target", "8",
           "--sources", "cartpole-i0-s1,cartpole-i1-s1,cartpole-i2-s1,cartpole-i3-s1", "--method", "multipolar",
           "--timesteps", str(timesteps), "--seed", f"1-{runs}", "--runs", str(out), "-j", jobs, "--overwrite"]
    return cmd + (["--backend", "ray", "--address", address] if backend == "ray" else [])


def cpu_ticks() -> tuple[int, int]:
    """(all, stolen) CPU ticks since boot, from the aggregate line of /proc/stat (Linux)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return sum(fields[:8]), fields[7]


def tree_cpu(root: int) -> float:
    """CPU seconds of `root` and every live descendant, reaped children included (cutime, cstime):
    a process that ends in between moves its time into its parent's, so deltas stay whole."""
    children: dict[int, list[int]] = {}
    stats: dict[int, list[str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            raw = (d / "stat").read_text()
        except OSError:
            continue
        f = raw[raw.rindex(")") + 2:].split()  # fields after the command name; f[1] is the parent
        stats[int(d.name)] = f
        children.setdefault(int(f[1]), []).append(int(d.name))
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        if pid in stats:
            f = stats[pid]
            total += sum(int(x) for x in f[11:15])  # utime stime cutime cstime
        todo.extend(children.get(pid, []))
    return total / TICK


def timed(way: str, runs: int, timesteps: int, out: Path, address: str, holder: int) -> dict[str, float]:
    (a0, s0), c0 = cpu_ticks(), tree_cpu(holder)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(transfer_cmd(way, runs, timesteps, out, address), check=True, capture_output=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    (a1, s1), c1 = cpu_ticks(), tree_cpu(holder)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime) + (c1 - c0 if way.startswith("ray") else 0.0)
    return {"wall": wall, "cpu_per_run": cpu / runs, "stolen": (s1 - s0) / max(1, a1 - a0)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--timesteps", type=int, default=10_000)
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER], stdout=subprocess.PIPE, text=True)
    address = holder.stdout.readline().strip()
    ray_start = time.perf_counter() - t0
    print(f"local Ray instance of 2 CPUs at {address}, started in {ray_start:.1f} s", file=sys.stderr)
    res: dict[str, list[dict[str, float]]] = {w: [] for w in WAYS}
    loads = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for rep in range(args.reps):
                for k in range(len(WAYS)):
                    way = WAYS[(k + rep) % len(WAYS)]
                    r = timed(way, args.runs, args.timesteps, Path(tmp) / way.replace(" ", ""), address, holder.pid)
                    res[way].append(r)
                    loads.append(os.getloadavg()[0])
                    print(f"rep {rep} {way}: {r['wall']:.1f} s for {args.runs} runs, {r['cpu_per_run']:.1f} CPU s "
                          f"per run, {r['stolen']:.1%} of CPU time stolen, load {loads[-1]:.1f}", file=sys.stderr)
    finally:
        holder.send_signal(signal.SIGTERM)
        holder.wait(60)
    summary = {}
    for way, rs in res.items():
        per_hour = sorted(args.runs * 3600 / r["wall"] for r in rs)
        summary[way] = {"runs_per_hour": statistics.median(per_hour), "range": [per_hour[0], per_hour[-1]],
                        "cpu_s_per_run": statistics.median(r["cpu_per_run"] for r in rs),
                        "stolen": statistics.median(r["stolen"] for r in rs)}
        s = summary[way]
        print(f"| {way} | {s['runs_per_hour']:.0f} ({s['range'][0]:.0f}-{s['range'][1]:.0f}) | "
              f"{s['cpu_s_per_run']:.1f} | {s['stolen']:.0%} |")
    print(json.dumps({"runs": args.runs, "timesteps": args.timesteps, "reps": args.reps, "ray_start_s": ray_start,
                      "load_1min": loads, "results": res, "summary": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
