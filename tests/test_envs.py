"""Every sampled parameter really changes the dynamics; instances never share state."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from multipolar_cli.envs import FAMILIES, get_family
from multipolar_cli.errors import UserError

CASES = [(f, p.name) for f in FAMILIES for p in FAMILIES[f].params]


def midpoint(family):
    return {p.name: (p.low + p.high) / 2 for p in family.params}


def rollout(env: gym.Env, actions, seed: int = 7) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    traj = [obs]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        traj.append(obs)
        if terminated or truncated:
            break
    return np.asarray(traj, dtype=np.float64)


def fixed_actions(env: gym.Env, n: int = 60, seed: int = 0):
    space = env.action_space
    space.seed(seed)
    return [space.sample() for _ in range(n)]


@pytest.mark.parametrize("family_name,param", CASES)
def test_each_parameter_changes_the_trajectory(family_name, param):
    family = get_family(family_name)
    base = midpoint(family)
    p = family.param(param)
    changed = {**base, param: p.low + 0.9 * (p.high - p.low)}
    env_a, env_b = family.make(base), family.make(changed)
    actions = fixed_actions(env_a)
    ta, tb = rollout(env_a, actions), rollout(env_b, actions)
    n = min(len(ta), len(tb))
    assert n > 3
    assert not np.allclose(ta[:n], tb[:n]), f"{family_name}.{param} has no effect on the dynamics"
    # and the same parameters replay exactly
    assert np.array_equal(rollout(family.make(base), actions), ta)


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_instances_in_one_process_are_isolated(family_name):
    family = get_family(family_name)
    p1 = midpoint(family)
    p2 = {p.name: p.low + 0.2 * (p.high - p.low) for p in family.params}
    alone = family.make(p1)
    actions = fixed_actions(alone)
    reference = rollout(alone, actions)
    a, b = family.make(p1), family.make(p2)
    oa, _ = a.reset(seed=7)
    b.reset(seed=7)

    def step_other() -> None:
        _, _, tb, trb, _ = b.step(b.action_space.sample())
        if tb or trb:
            b.reset()

    traj = [oa]
    for act in actions:  # interleave: step the other instance around every step
        step_other()
        oa, _, term, trunc, _ = a.step(act)
        traj.append(oa)
        if term or trunc:
            break
        step_other()
    assert np.array_equal(np.asarray(traj, dtype=np.float64), reference)


def test_class_defaults_untouched():
    from gymnasium.envs.classic_control.acrobot import AcrobotEnv

    get_family("acrobot").make({p.name: p.low for p in get_family("acrobot").params})
    assert AcrobotEnv.LINK_MASS_1 == 1.0 and AcrobotEnv.LINK_MOI == 1.0 and AcrobotEnv.LINK_COM_POS_2 == 0.5


def test_cartpole_derived_quantities_recomputed():
    env = get_family("cartpole").make({"length": 2.0, "force": 10.0, "gravity": 9.8, "pole_mass": 1.5, "cart_mass": 2.0})
    u = env.unwrapped
    assert u.total_mass == pytest.approx(3.5)
    assert u.polemass_length == pytest.approx(3.0)


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_env_checker(family_name):
    family = get_family(family_name)
    env = family.make(midpoint(family))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_observations_stay_in_the_space_at_the_ranges_corners(family_name):
    """The paper's ranges reach beyond the stock envs' defaults; the declared spaces must still hold."""
    family = get_family(family_name)
    rng = np.random.default_rng(0)
    for _ in range(3):
        params = {p.name: (p.low, p.high)[rng.integers(2)] for p in family.params}
        env = family.make(params)
        env.action_space.seed(0)
        obs, _ = env.reset(seed=0)
        for _ in range(300):
            assert env.observation_space.contains(obs), (params, obs)
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                obs, _ = env.reset()
        env.close()


def test_bad_params_are_user_errors():
    family = get_family("cartpole")
    with pytest.raises(UserError, match="missing"):
        family.make({"length": 1.0})
    with pytest.raises(UserError, match="admissible"):
        family.make({**midpoint(family), "pole_mass": -1.0})
