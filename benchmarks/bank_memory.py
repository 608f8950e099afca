"""What the source bank's memory traffic costs a training run: MULTIPOLAR against itself with one
set of source weights shared by all K sources (the same ops and shapes, 1/K of the bank's data).

    .venv/bin/python benchmarks/bank_memory.py --env cartpole --k 64
    .venv/bin/python benchmarks/bank_memory.py --env lunarlander --k 4 --pairs 30
    .venv/bin/python benchmarks/bank_memory.py --env cartpole --k 64 --control   # both real: the harness's own bias

Both models are `throughput.make_model(env, k)` and train in lockstep (`throughput.Lockstep`),
pinned to one CPU; a pair is one chunk of each, each going first once. The ratio is real-bank CPU
time / shared-bank CPU time (> 1: the shared bank is faster), median over pairs with a 95 %
bootstrap CI. The shared bank gives other actions, so the two runs part; on CartPole and
LunarLander a step's cost does not depend on the actions taken. `--control` times two real models
the same way: what the harness gives for no difference (on this host 1.003 (0.992-1.008) for
CartPole K = 64, 2026-12-21). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import sys

from pinning import pin_to_one_cpu

if __name__ == "__main__":
    pin_to_one_cpu(sys.argv)  # before throughput's imports start NumPy's and torch's threads

import numpy as np  # noqa: E402
import throughput as T  # noqa: E402

from multipolar_cli.training.runner import set_threads  # noqa: E402


def share_weights(model) -> int:
    """Every source of the model's bank reads the first source's weights (broadcast views, stride 0):
    the same matmuls over 1/K of the data. Returns the bytes of weights the bank reads per call before."""
    mlp = model.env.bank._single  # (SB3's VecEnvWrapper finds `bank` on SourceActions, under VecNormalize too)
    if mlp is None:
        raise SystemExit("the bank must be one stack of same-shaped MLP sources")
    before = weight_bytes(mlp)
    mlp.w1_joint = np.ascontiguousarray(np.tile(mlp.w1_joint[:, :mlp.hidden0], (1, mlp.n)))
    mlp.weights = [np.broadcast_to(w[:1], w.shape) for w in mlp.weights]
    mlp.biases = [np.broadcast_to(b[:1], b.shape) for b in mlp.biases]
    mlp.b1_joint = np.tile(mlp.b1_joint[:mlp.hidden0], mlp.n)
    mlp.reset_tiles()
    return before


def weight_bytes(mlp) -> int:
    return sum(w.nbytes for w in mlp.weights)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="cartpole", choices=T.ENVS)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--control", action="store_true", help="both models with the real bank")
    ap.add_argument("--cpu", type=int, default=None, help="as throughput.py's")
    args = ap.parse_args(argv)
    set_threads(1)
    (real, chunk, warm), (shared, _, _) = T.make_model(args.env, args.k), T.make_model(args.env, args.k)
    nbytes = weight_bytes(shared.env.bank._single) if args.control else share_weights(shared)
    for m in (real, shared):
        m.learn(warm, reset_num_timesteps=False)
    lock = T.Lockstep((real, shared), T.LOCKSTEP)
    ratios = []
    for _ in range(args.pairs):
        a, b = lock.run(real, chunk), lock.run(shared, chunk)
        ratios.append((a[id(real)] + b[id(real)]) / (a[id(shared)] + b[id(shared)]))
    med, lo, hi = T.bootstrap_median(ratios)
    other = "real (control)" if args.control else "shared-weights"
    print(f"{args.env} K={args.k}: the bank's weights {nbytes / 2**20:.2f} MiB; real / {other} CPU time "
          f"{med:.4f} (95 % CI {lo:.4f}-{hi:.4f}), {args.pairs} pairs in lockstep")
    return 0


if __name__ == "__main__":
    sys.exit(main())
