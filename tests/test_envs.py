"""Every sampled parameter really changes the dynamics; instances never share state."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from multipolar_cli.envs import FAMILIES, get_family
from multipolar_cli.envs.check import check_family
from multipolar_cli.errors import UserError


def midpoint(family):
    return {p.name: (p.low + p.high) / 2 for p in family.params}


@pytest.mark.parametrize("family_name", list(FAMILIES))
def test_each_parameter_changes_the_trajectory(family_name):
    """What `multipolar envs check` runs: each parameter against the midpoints, same actions and seed;
    the same parameters replay exactly, also with another instance stepped in between."""
    result = check_family(get_family(family_name), steps=60)
    assert len(result.params) == len(get_family(family_name).params)
    assert not result.no_effect, f"{family_name}: {result.no_effect} have no effect on the dynamics"
    assert result.deterministic and result.isolated, result
    assert result.preset_error is None and result.ok


def test_the_check_finds_a_parameter_without_effect():
    """The authors' CartPole code (physics `original`) never recomputes total_mass: cart_mass does nothing."""
    result = check_family(get_family("cartpole"), steps=60, physics="original")
    assert result.no_effect == ["cart_mass"] and not result.ok
    assert next(p for p in result.params if p.name == "cart_mass").max_obs_diff == 0.0
    assert all(p.max_obs_diff > 1e-3 for p in result.params if p.name != "cart_mass")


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
    # any caller's value that is not a float (an int past float's range, as JSON allows) is one line
    for bad in (10**400, 10**5000, "0.5", b"0.5", None, True, np.bool_(True), math.nan):
        with pytest.raises(UserError, match="length: value .* is not a finite number"):
            family.check_params({**midpoint(family), "length": bad})
