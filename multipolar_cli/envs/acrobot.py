"""Acrobot (paper Table 2) on gymnasium's Acrobot-v1."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym

from multipolar_cli.envs.base import EnvFamily, Param, with_defaults

PARAMS = (
    Param("length_1", 0.3, 1.3, "link 1 length `LINK_LENGTH_1` [m] (default 1)"),
    Param("length_2", 0.3, 1.3, "link 2 length `LINK_LENGTH_2` [m] (default 1)"),
    Param("mass_1", 0.5, 1.5, "link 1 mass `LINK_MASS_1` [kg] (default 1)"),
    Param("mass_2", 0.5, 1.5, "link 2 mass `LINK_MASS_2` [kg] (default 1)"),
    Param("com_1", 0.05, 0.95, "link 1 centre of mass, fraction of link 1's length (default 0.5)", valid_high=1.0),
    Param("com_2", 0.05, 0.95, "link 2 centre of mass, fraction of link 2's length (default 0.5)", valid_high=1.0),
    Param("moi", 0.25, 1.5, "moment of inertia of both links `LINK_MOI` [kg m^2] (default 1)"),
)
PARAMS = with_defaults(PARAMS, length_1=1.0, length_2=1.0, mass_1=1.0, mass_2=1.0, com_1=0.5, com_2=0.5, moi=1.0)


def apply(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    # AcrobotEnv keeps these as class attributes; setting them on the instance keeps instances apart.
    u = env.unwrapped
    u.LINK_LENGTH_1 = params["length_1"]
    u.LINK_LENGTH_2 = params["length_2"]
    u.LINK_MASS_1 = params["mass_1"]
    u.LINK_MASS_2 = params["mass_2"]
    # gymnasium's dynamics never read LINK_LENGTH_2 (rendering only): link 2's length reaches them
    # through its centre of mass, placed as a fraction of the link's own length.
    u.LINK_COM_POS_1 = params["com_1"] * params["length_1"]
    u.LINK_COM_POS_2 = params["com_2"] * params["length_2"]
    u.LINK_MOI = params["moi"]
    return env


PRESET = {
    "algorithm": "ppo",
    "timesteps": 200_000,
    "n_envs": 16,
    "n_steps": 256,
    "batch_size": 512,
    "n_epochs": 4,
    "gamma": 0.99,
    "gae_lambda": 0.94,
    "learning_rate": 2.5e-4,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    # stable-baselines 2 PPO2, which the paper ran, clips the value function with the policy's clip range
    # and takes the larger of the clipped and unclipped squared errors (training/ppo.py)
    "clip_range_vf": 0.2,
    "value_loss": "ppo2",
    "net_arch": [64, 64],
    "activation": "tanh",
    "normalize_obs": True,
    "normalize_reward": True,
}

FAMILY = EnvFamily(
    name="acrobot",
    env_id="Acrobot-v1",
    paper_table="Table 2",
    params=PARAMS,
    apply=apply,
    algorithm="ppo",
    preset=PRESET,
)
