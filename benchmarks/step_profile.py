"""Where a training step's time goes: plain SB3 PPO/SAC against MULTIPOLAR, component by component.

    .venv/bin/python benchmarks/step_profile.py --env cartpole --k 4
    .venv/bin/python benchmarks/step_profile.py --env lunarlander --k 4 --steps 3000

Both models train in lockstep, as in `throughput.py` (two threads handing a baton to each other
every `--lockstep` env or optimizer steps, so both meet the host's speed of the same few
milliseconds; `--lockstep 0` alternates whole chunks). Timers wrap the per-step path (the envs, the
source bank, the observation's conversion to tensors, the policy's forward and its parts, the
rollout/replay buffer, and each update's parts). Each timed call is measured in CPU time of its own
thread (`thread_time_ns`: time spent waiting, for a CPU or for the baton, does not count); the
figure per vectorised env step is the calls' total over the steps. Parts nest (indented rows are
inside `policy.forward` and `policy.evaluate_actions`; `env.bank` is inside `env.SourceActions`,
which holds `env.DummyVecEnv`). The process pins itself to one CPU at start-up, as `throughput.py`
does (`--cpu`). A timer costs ~0.6 us of CPU a call, and the hand-overs' own CPU lands in both
models' collect, update and optimizer rows alike, so the table is for attribution; `throughput.py`
gives the ratios.
"""

from __future__ import annotations

import argparse
import gc
import sys
import threading
import time
from collections import defaultdict

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from pinning import pin_to_one_cpu  # noqa: E402

if __name__ == "__main__":
    pin_to_one_cpu(sys.argv)  # as throughput.py: before NumPy and torch start their threads

import torch as th  # noqa: E402
from throughput import LOCKSTEP, Lockstep, describe_host, host_kernels, make_model  # noqa: E402

from multipolar_cli.training.runner import set_threads  # noqa: E402

CALLS: dict[tuple[str, str], list[int]] = defaultdict(list)
CURRENT = threading.local()  # .tag: the model whose training loop runs in this thread


def timed(name: str, fn, tag: str | None = None):
    """`fn` timed under `name`, for the model `tag` (None: the model of the calling thread)."""
    def wrapper(*args, **kwargs):
        t0 = time.thread_time_ns()
        try:
            return fn(*args, **kwargs)
        finally:
            CALLS[(tag or getattr(CURRENT, "tag", ""), name)].append(time.thread_time_ns() - t0)

    return wrapper


def tagged(tag: str, fn):
    """`fn` run with this thread's model set to `tag` (a model's collect and update)."""
    def wrapper(*args, **kwargs):
        CURRENT.tag = tag
        return fn(*args, **kwargs)

    return wrapper


def instrument(model, tag: str) -> None:
    """Timers on one model's per-step path (instance attributes: the other model is untouched)."""
    from multipolar_cli.training.wrappers import SourceActions

    def patch(obj, attr: str, name: str) -> None:
        setattr(obj, attr, timed(name, getattr(obj, attr), tag))

    venv = model.env
    while True:  # every wrapper's step_wait: VecNormalize, SourceActions, the raw DummyVecEnv
        patch(venv, "step_wait", f"env.{type(venv).__name__}")
        if isinstance(venv, SourceActions):
            patch(venv, "bank", "env.bank")
        if not hasattr(venv, "venv"):
            break
        venv = venv.venv
    p = model.policy
    patch(model, "collect_rollouts", "collect (all)")
    patch(model, "train", "update (all)")
    for attr in ("collect_rollouts", "train"):  # for the shared timers below (backward, obs_as_tensor)
        setattr(model, attr, tagged(tag, getattr(model, attr)))
    if hasattr(model, "rollout_buffer"):  # PPO
        patch(p, "forward", "policy.forward")
        patch(p, "extract_features", "  extract_features")
        patch(p.mlp_extractor, "forward", "  mlp_extractor")
        patch(p.action_net, "forward", "  action_net")
        patch(p.value_net, "forward", "  value_net")
        patch(p, "_get_action_dist_from_latent", "  distribution")
        patch(p, "evaluate_actions", "policy.evaluate_actions")
        patch(model.rollout_buffer, "add", "buffer.add")
        patch(model.rollout_buffer, "_get_samples", "buffer._get_samples")
        patch(p.optimizer, "step", "optimizer.step")
    else:  # SAC
        patch(model, "predict", "predict (act)")
        patch(p.actor, "forward", "actor.forward")
        patch(p.actor, "action_log_prob", "actor.action_log_prob")
        patch(p.critic, "forward", "critic.forward")
        patch(p.critic_target, "forward", "critic_target.forward")
        patch(model.replay_buffer, "add", "buffer.add")
        patch(model.replay_buffer, "sample", "buffer.sample")
        patch(p.actor.optimizer, "step", "actor optimizer.step")
        patch(p.critic.optimizer, "step", "critic optimizer.step")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="cartpole")
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--steps", type=int, default=None, help="env steps per model (default: 8 chunks, at least 8,192)")
    ap.add_argument("--cpu", type=int, default=None, help="as throughput.py's (applied at start-up)")
    ap.add_argument("--lockstep", type=int, default=LOCKSTEP, metavar="N",
                    help="hand over every N env/optimizer steps, as throughput.py's (0: alternate whole chunks)")
    args = ap.parse_args(argv)
    set_threads(1)
    # tensor.backward is a class attribute: one wrapper, attributed to the model whose chunk runs
    th.Tensor.backward = timed("loss.backward", th.Tensor.backward)
    th.nn.utils.clip_grad_norm_ = timed("clip_grad_norm_", th.nn.utils.clip_grad_norm_)
    import stable_baselines3.common.on_policy_algorithm as opa

    opa.obs_as_tensor = timed("obs_as_tensor", opa.obs_as_tensor)
    models, chunk = {}, None
    for tag, k in (("plain", 0), (f"K={args.k}", args.k)):
        models[tag], chunk, warm = make_model(args.env, k)
        models[tag].learn(warm, reset_num_timesteps=False)
        instrument(models[tag], tag)
    steps = args.steps or max(8 * chunk, 8192)
    n_chunks = max(1, steps // chunk)
    lock = Lockstep(models.values(), args.lockstep) if args.lockstep > 0 else None
    for i in range(n_chunks):
        order = list(models) if i % 2 == 0 else list(models)[::-1]
        if lock:
            lock.run(models[order[0]], chunk)
            continue
        for tag in order:
            gc.collect()
            models[tag].learn(chunk, reset_num_timesteps=False)
    tags = list(models)
    n_envs = models[tags[0]].n_envs
    vec_steps = n_chunks * chunk / n_envs
    names = sorted({name for _, name in CALLS}, key=lambda n: (n.startswith("  "), n))
    order = []
    for n in ["collect (all)", "obs_as_tensor", "policy.forward", "predict (act)", "actor.forward",
              "env.VecNormalize", "env.SourceActions", "env.bank", "env.DummyVecEnv", "buffer.add",
              "update (all)", "buffer._get_samples", "buffer.sample", "policy.evaluate_actions",
              "actor.action_log_prob", "critic.forward", "critic_target.forward", "loss.backward",
              "clip_grad_norm_", "optimizer.step", "actor optimizer.step", "critic optimizer.step"]:
        if n in names:
            order.append(n)
            if n == "policy.forward":
                order += [m for m in names if m.startswith("  ")]
    print(f"{args.env}: us per vectorised step ({n_envs} envs; {vec_steps:,.0f} vectorised steps per model), "
          f"{time.strftime('%Y-%m-%d %H:%M')}, load average {open('/proc/loadavg').read().split()[0]}\n"
          f"{describe_host(host_kernels())}")
    print(f"{'component':<28}" + "".join(f"{t:>12}{'calls/step':>11}" for t in tags) + f"{'extra':>10}")
    for n in order:
        row, vals = f"{n:<28}", []
        for t in tags:
            v = CALLS.get((t, n), [])
            per_step = sum(v) / vec_steps / 1000
            vals.append(per_step)
            row += f"{per_step:>12.1f}{len(v) / vec_steps:>11.3f}"
        print(row + f"{vals[1] - vals[0]:>+10.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
