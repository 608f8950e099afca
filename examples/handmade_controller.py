"""A hand-made controller as a MULTIPOLAR source, next to learned ones.

A CartPole balancing rule, push right when  theta + 0.5 * theta_dot + 0.05 * x + 0.1 * x_dot > 0,
is a linear layer with two outputs (push left, push right) and the "argmax" output rule. Saved with
`save_source`, it is a zoo entry like any trained policy (safetensors, validated metadata), and
`multipolar transfer` aggregates it with learned sources.

Run from the repository root:
    .venv/bin/python examples/handmade_controller.py
    .venv/bin/multipolar transfer --instances zoo/instances/cartpole.json --target 8 --zoo myzoo \\
        --sources cartpole-pd-controller,cartpole-i0-s1,cartpole-i2-s1 --method multipolar --timesteps 50000
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from multipolar_cli.envs import get_family
from multipolar_cli.deploy.evaluate import compare
from multipolar_cli.envs.instances import read
from multipolar_cli.zoo.sources import SourceActor
from multipolar_cli.zoo.store import env_spaces
from multipolar_cli.zoo.store import Zoo, save_source, shipped_zoo

gains = np.array([0.05, 0.1, 1.0, 0.5], dtype=np.float32)  # x, x_dot, theta, theta_dot
controller = SourceActor(weights=[np.stack([-gains, gains])], biases=[np.zeros(2, np.float32)],
                         activation="tanh", output="argmax")  # no hidden layer: activation unused

family = get_family("cartpole")
instance = read(shipped_zoo() / "instances" / "cartpole.json").get(0)  # the machine it was tuned on
obs_spec, act_spec = env_spaces(family, instance.params)
zoo = Path("myzoo")
zoo.mkdir(exist_ok=True)
for p in shipped_zoo().glob("cartpole-*.safetensors"):  # learned sources beside it
    shutil.copy(p, zoo / p.name)
scores = compare(family, instance.params, controller, episodes=5)
save_source(zoo, controller, {
    "id": "cartpole-pd-controller", "family": "cartpole", "env_id": family.env_id,
    "instance": {"id": instance.id, "params": instance.params, "key": instance.key("cartpole")},
    "algorithm": "handmade", "hyperparameters": {"gains": gains.tolist()}, "seed": 0, "timesteps": 0,
    "final_return": scores["source"]["mean"], "n_train_episodes": 0,
    "observation_space": obs_spec.model_dump(), "action_space": act_spec.model_dump()}, overwrite=True)
print(f"controller in its own instance: {scores['source']['mean']:.1f} (random policy {scores['random']['mean']:.1f})")
print([m.id for m in Zoo(zoo).list("cartpole")])
