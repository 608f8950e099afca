"""MULTIPOLAR from Python: four shipped CartPole sources, one held-out target instance.

Run from the repository root:  .venv/bin/python examples/python_api.py
"""

from __future__ import annotations

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from multipolar_cli.training.callbacks import EpisodeLog
from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import read
from multipolar_cli.training.policies import MultipolarPolicy
from multipolar_cli.zoo.sources import SourceActions, SourceBank
from multipolar_cli.zoo.store import Zoo, shipped_zoo

family = get_family("cartpole")
target = read(shipped_zoo() / "instances" / "cartpole.json").get(8)
zoo = Zoo()
bank = SourceBank([zoo.load(f"cartpole-i{i}-s1").actor for i in range(4)])

venv = SourceActions(make_vec_env(lambda: family.make(target.params), n_envs=8, seed=1, vec_env_cls=DummyVecEnv), bank)
model = PPO(MultipolarPolicy, venv, n_steps=32, batch_size=256, n_epochs=20, gamma=0.98, gae_lambda=0.8,
            learning_rate=1e-3, seed=1, policy_kwargs=dict(net_arch=[64, 64], method="multipolar"))
episodes = EpisodeLog()
model.learn(20_000, callback=episodes)
print(f"{len(episodes.rows)} training episodes, mean return {np.mean([r[2] for r in episodes.rows]):.1f}")
print("theta_agg (K x D):\n", model.policy.action_net.theta_agg.detach().numpy().round(3))
