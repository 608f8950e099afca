"""CartPole (paper Table 1) on gymnasium's CartPole-v1."""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium as gym

from multipolar_cli.envs.base import EnvFamily, Param, Physics, with_defaults

PARAMS = (
    # gymnasium's `length` is half the pole's length (default 0.5); the paper's range applies to it,
    # as in the authors' code.
    Param("length", 0.1, 3.0, "pole half-length `length` [m] (gymnasium default 0.5)"),
    Param("force", 6.0, 13.0, "push force magnitude `force_mag` [N] (default 10)"),
    # The paper lists gravity as [-14, -6]; gymnasium stores its magnitude.
    Param("gravity", 6.0, 14.0, "gravity magnitude g [m/s^2] (default 9.8)"),
    Param("pole_mass", 0.1, 3.0, "pole mass `masspole` [kg] (default 0.1)"),
    Param("cart_mass", 0.3, 4.0, "cart mass `masscart` [kg] (default 1.0)"),
)
PARAMS = with_defaults(PARAMS, length=0.5, force=10.0, gravity=9.8, pole_mass=0.1, cart_mass=1.0)


def apply_original(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    """The authors' wrapper: the attributes are set after construction, and nothing more."""
    u = env.unwrapped
    u.length = params["length"]
    u.force_mag = params["force"]
    u.gravity = params["gravity"]
    u.masspole = params["pole_mass"]
    u.masscart = params["cart_mass"]
    return env


def apply(env: gym.Env, params: Mapping[str, float]) -> gym.Env:
    u = apply_original(env, params).unwrapped
    # CartPoleEnv caches these two in __init__; without recomputing them the masses and the
    # length would not reach the dynamics (the authors' original code fell into this).
    u.total_mass = u.masspole + u.masscart
    u.polemass_length = u.masspole * u.length
    return env


ORIGINAL = Physics(
    name="original",
    apply=apply_original,
    doc="the authors' code: total_mass (1.1) and polemass_length (0.05) stay at gymnasium's cached defaults, "
        "so cart_mass has no effect and pole_mass acts only in the pole-acceleration denominator",
)


# rl-baselines-zoo / the authors' stable-baselines settings (reference-facts section 1).
PRESET = {
    "algorithm": "ppo",
    "timesteps": 100_000,
    "n_envs": 8,
    "n_steps": 32,
    "batch_size": 256,
    "n_epochs": 20,
    "gamma": 0.98,
    "gae_lambda": 0.8,
    "learning_rate": "lin_1e-3",
    "clip_range": "lin_0.2",
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    # stable-baselines 2 PPO2, which the paper ran, clips the value function with the policy's clip range
    # and takes the larger of the clipped and unclipped squared errors (training/ppo.py)
    "clip_range_vf": "lin_0.2",
    "value_loss": "ppo2",
    "net_arch": [64, 64],
    "activation": "tanh",
    "normalize_obs": False,
    "normalize_reward": False,
}

FAMILY = EnvFamily(
    name="cartpole",
    env_id="CartPole-v1",
    paper_table="Table 1",
    params=PARAMS,
    apply=apply,
    algorithm="ppo",
    preset=PRESET,
    physics_variants=(ORIGINAL,),
)
