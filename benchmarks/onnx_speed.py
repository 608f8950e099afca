"""Actions/s of an exported target in onnxruntime against `Target.act`, measured side by side.

    .venv/bin/python benchmarks/onnx_speed.py                 # CartPole and Hopper, K = 4, batch 1 and 1024
    .venv/bin/python benchmarks/onnx_speed.py --reps 7 --seconds 2 --json out.json

Each target is a real run folder: a MULTIPOLAR target over four shipped zoo sources (CartPole
`cartpole-i0..i3-s1`, target instance 8; Hopper `hopper-i0..i3-s1`, target instance 4), trained for
a few hundred steps (speed does not depend on skill), then exported with `multipolar export`'s code.
Both sides use one thread (torch and BLAS for `Target.act`, `intra_op_num_threads = 1` for
onnxruntime) on the same raw observations from `probe_observations`. The two alternate within every
repetition, the order switching each time; the ratio (ONNX / Target.act) is taken within a repetition,
then the median and range over repetitions. Rates are given per wall second and per CPU second of
this process: on a shared, busy host the second is the steadier measure of the code's own cost.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from multipolar_cli.deploy.onnx_export import OnnxPolicy, export, probe_observations
from multipolar_cli.deploy.target import load_target
from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import read
from multipolar_cli.training import jobs as training
from multipolar_cli.training.config import resolve
from multipolar_cli.training.runner import set_threads
from multipolar_cli.zoo.store import Zoo, shipped_zoo

SETUPS = {  # env: (target instance, sources, overrides, steps)
    "cartpole": (8, [f"cartpole-i{i}-s1" for i in range(4)], {"n_envs": 2, "n_steps": 64, "batch_size": 64}, 256),
    "hopper": (4, [f"hopper-i{i}-s1" for i in range(4)], {"n_envs": 2, "n_steps": 64, "batch_size": 64}, 256),
}


def make_target(env: str, work: Path) -> tuple[str, Path]:
    target_id, ids, overrides, steps = SETUPS[env]
    family = get_family(env)
    zoo = Zoo(shipped_zoo())
    job = training.make_transfer_job(family, read(shipped_zoo() / "instances" / f"{env}.json").get(target_id),
                                     "multipolar", 1, resolve(family, overrides, steps), [zoo.load(i) for i in ids],
                                     zoo, work / "runs")
    run = training.run_transfer(job, lambda *a: None)["path"]
    return run, export(run, work / f"{env}.onnx")


def rate(act, obs, seconds: float) -> tuple[float, float]:
    """Actions per wall second and per CPU second of this process (which other processes on a shared
    host do not take away) of `act` on the batch `obs`, over about `seconds` after one warm-up call."""
    act(obs)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while (elapsed := time.perf_counter() - t0) < seconds:
        act(obs)
        n += 1
    return n * len(obs) / elapsed, n * len(obs) / (time.process_time() - c0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default="cartpole,hopper")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=1.0, help="measuring time per side per repetition")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    args = ap.parse_args(argv)
    set_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for env in args.envs.split(","):
            run, path = make_target(env, Path(tmp))
            target, graph = load_target(run), OnnxPolicy(path, threads=1)
            for batch in (1, 1024):
                obs = probe_observations(target, max(batch, 2), seed=0)[:batch]
                sides = {"target.act": target.act, "onnxruntime": graph.act}
                wall: dict[str, list[float]] = {s: [] for s in sides}
                cpu: dict[str, list[float]] = {s: [] for s in sides}
                for rep in range(args.reps):
                    for s in (list(sides) if rep % 2 == 0 else list(sides)[::-1]):
                        w, c = rate(sides[s], obs, args.seconds)
                        wall[s].append(w)
                        cpu[s].append(c)
                    print(f"{env} batch {batch} rep {rep}: " + ", ".join(f"{s} {wall[s][-1]:,.0f}/s ({cpu[s][-1]:,.0f}"
                                                                       "/CPU s)" for s in sides), file=sys.stderr)
                row = {"env": env, "K": 4, "batch": batch}
                for clock, speeds in (("wall", wall), ("cpu", cpu)):
                    ratios = [o / t for o, t in zip(speeds["onnxruntime"], speeds["target.act"])]
                    row[clock] = {"target_act": statistics.median(speeds["target.act"]),
                                  "onnxruntime": statistics.median(speeds["onnxruntime"]),
                                  "ratio": statistics.median(ratios), "ratio_min": min(ratios),
                                  "ratio_max": max(ratios), "runs": {s: [round(x) for x in v] for s, v in speeds.items()}}
                rows.append(row)
    for clock, what in (("wall", "actions per wall second"), ("cpu", "actions per CPU second of the process")):
        print(f"\n{what}, one thread, median of {args.reps} repetitions; ratio = onnxruntime / Target.act "
              "within a repetition (median, range)")
        print("| env | K | batch | Target.act | onnxruntime | ratio (range) |")
        print("|---|---|---|---|---|---|")
        for row in rows:
            r = row[clock]
            print(f"| {row['env']} | {row['K']} | {row['batch']} | {r['target_act']:,.0f} | {r['onnxruntime']:,.0f} | "
                  f"{r['ratio']:.2f} ({r['ratio_min']:.2f}-{r['ratio_max']:.2f}) |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
