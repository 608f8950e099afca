"""gymnasium's Pendulum-v1 as a multipolar environment family: a plugin, registered by this package's
entry point (pyproject.toml, group `multipolar.envs`), not by editing multipolar.

What reaches the dynamics (gymnasium 1.x, `gymnasium/envs/classic_control/pendulum.py`): `step()`
reads `self.g`, `self.m`, `self.l` and clips the torque to `self.max_torque` on every call, so the
first three need only be set on the env. The action space, though, is built from `max_torque` once,
in `__init__`, as Box(-2, 2): a larger `max_torque` set afterwards would never be used, since a
policy's actions stay inside the space (SB3 clips PPO's and rescales SAC's to its bounds). And
sources from instances with different bounds would not fit one target. So actions here are
fractions of the instance's own motor: [-1, 1] scaled to [-max_torque, max_torque] by gymnasium's
RescaleAction, one action space for every instance, as CartPole's `force` or LunarLander's engine
powers are strengths behind a fixed action space. `multipolar envs check pendulum` confirms that
each of the four parameters changes the trajectory.
"""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction

from multipolar_cli.envs import EnvFamily, Param, with_defaults

PARAMS = with_defaults(
    (
        Param("m", 0.5, 1.5, "pendulum mass `m` [kg] (gymnasium default 1)"),
        Param("l", 0.5, 1.5, "pendulum length `l` [m] (default 1)"),
        Param("g", 8.0, 12.0, "gravity `g` [m/s^2] (default 10)", valid_low_inclusive=True),
        Param("max_torque", 1.5, 2.5, "motor torque at action 1, `max_torque` [N m] (default 2)"),
    ),
    m=1.0, l=1.0, g=10.0, max_torque=2.0,
)


def apply(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    u = env.unwrapped
    u.m, u.l, u.g = params["m"], params["l"], params["g"]
    u.max_torque = params["max_torque"]
    u.action_space = gym.spaces.Box(-u.max_torque, u.max_torque, shape=(1,), dtype=np.float32)
    return RescaleAction(env, np.float32(-1.0), np.float32(1.0))


# RL Baselines3 Zoo's SAC for Pendulum-v1 (hyperparams/sac.yml: n_timesteps 20000, learning_rate 1e-3),
# everything else Stable-Baselines3's SAC defaults, written out: a replay buffer of 1e6, learning
# from step 100, batches of 256, tau 0.005, gamma 0.99, one gradient step per env step, automatic
# entropy coefficient, two hidden layers of 256 ReLU units. (RL Zoo's PPO for Pendulum needs gSDE,
# which multipolar's PPO does not have.) SAC squashes its actions into the bounds, so the scaled
# action space above leaves these settings as they were tuned.
PRESET = {
    "algorithm": "sac",
    "timesteps": 20_000,
    "n_envs": 1,
    "learning_rate": 1e-3,
    "buffer_size": 1_000_000,
    "learning_starts": 100,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
    "net_arch": [256, 256],
    "activation": "relu",
    "normalize_obs": False,
    "normalize_reward": False,
}

FAMILY = EnvFamily(
    name="pendulum",
    env_id="Pendulum-v1",
    params=PARAMS,
    apply=apply,
    algorithm="sac",
    preset=PRESET,
    notes="actions in [-1, 1] are fractions of max_torque; observations are cos, sin and angular speed "
          "(clipped to 8 rad/s, gymnasium's max_speed); episodes are 200 steps",
)
