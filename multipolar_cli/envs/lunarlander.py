"""LunarLanderContinuous (paper Table 3) on gymnasium's LunarLander-v3 with continuous actions.

gymnasium keeps these parameters as module globals of `lunar_lander`, read in reset() and step().
Patching the shared module would make every instance in the process (and any later one) use the
last values set. Each instance therefore gets its own private copy of the module: its class reads
its own globals, so instances with different parameters coexist in one process.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from types import ModuleType

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d import lunar_lander

from multipolar_cli.envs.base import EnvFamily, Param, with_defaults

ENV_ID = "multipolar/LunarLanderContinuous-v3"

PARAMS = (
    Param("side_engine_height", 10.0, 20.0, "`SIDE_ENGINE_HEIGHT`, side engines' height on the lander (default 14)"),
    Param("scale", 25.0, 50.0, "`SCALE`, world units per pixel: sizes and speeds of the game (default 30)"),
    Param("initial_random", 500.0, 1500.0, "`INITIAL_RANDOM`, bound of the random force at reset (default 1000)",
          valid_low=0.0, valid_low_inclusive=True),
    Param("main_engine_power", 10.0, 40.0, "`MAIN_ENGINE_POWER` (default 13)"),
    Param("side_engine_power", 0.5, 2.0, "`SIDE_ENGINE_POWER` (default 0.6)"),
    Param("side_engine_away", 8.0, 18.0, "`SIDE_ENGINE_AWAY`, side engines' horizontal offset (default 12)"),
)
PARAMS = with_defaults(PARAMS, side_engine_height=14.0, scale=30.0, initial_random=1000.0, main_engine_power=13.0,
                       side_engine_power=0.6, side_engine_away=12.0)

GLOBALS = {
    "side_engine_height": "SIDE_ENGINE_HEIGHT",
    "scale": "SCALE",
    "initial_random": "INITIAL_RANDOM",
    "main_engine_power": "MAIN_ENGINE_POWER",
    "side_engine_power": "SIDE_ENGINE_POWER",
    "side_engine_away": "SIDE_ENGINE_AWAY",
}


def private_module() -> ModuleType:
    """A fresh execution of gymnasium's lunar_lander module, with globals of its own."""
    spec = importlib.util.find_spec(lunar_lander.__name__)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def make_lander(**kwargs) -> gym.Env:
    module = private_module()
    env = module.LunarLander(continuous=True, **kwargs)
    env.physics_module = module
    return env


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=make_lander, max_episode_steps=1000, reward_threshold=200)


def apply(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    module = env.unwrapped.physics_module
    for name, global_name in GLOBALS.items():
        setattr(module, global_name, params[name])
    # gymnasium's bounds (|y| <= 2.5, |angle| <= 2pi, ...) hold for the default engines only: with the
    # paper's stronger main engine and smaller scale the lander flies higher and spins further.
    # Position, velocity, angle and angular velocity are unbounded; the leg contacts stay in [0, 1].
    space = env.unwrapped.observation_space
    low, high = space.low.copy(), space.high.copy()
    low[:6], high[:6] = -np.inf, np.inf
    env.unwrapped.observation_space = gym.spaces.Box(low, high, dtype=space.dtype)
    return env


# The authors' stable-baselines SAC defaults (reference-facts section 1); buffer size, tau, train
# frequency and gradient steps are stable-baselines' SAC defaults, which the paper kept.
PRESET = {
    "algorithm": "sac",
    "timesteps": 500_000,
    "n_envs": 1,
    "learning_rate": 3e-4,
    "buffer_size": 50_000,
    "learning_starts": 1000,
    "batch_size": 256,
    "tau": 0.005,
    "gamma": 0.99,
    "train_freq": 1,
    "gradient_steps": 1,
    "ent_coef": "auto",
    "net_arch": [64, 64],
    "activation": "relu",
    "normalize_obs": False,
    "normalize_reward": False,
}

FAMILY = EnvFamily(
    name="lunarlander",
    env_id=ENV_ID,
    paper_table="Table 3",
    params=PARAMS,
    apply=apply,
    algorithm="sac",
    preset=PRESET,
)
