"""Instances a simulator cannot survive: `sample-envs` refuses ranges that reach them and `transfer` such a
target of a file written by other means, in one line each; a run that meets one anyway fails with the
reason in one line, not a traceback."""

from __future__ import annotations

import json
import os
import warnings

import pytest

from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import Instance, InstanceSet, Range, parse_range, read, write
from multipolar_cli.errors import UserError
from multipolar_cli.training import jobs as training
from multipolar_cli.training.config import resolve
from multipolar_cli.training.jobs import HELD_WARNINGS, _runtime_warnings_held
from multipolar_cli.zoo.store import Zoo

from tests.conftest import run_cli


def written_by_hand(path, family: str, ranges: list[str]) -> None:
    """An instances file of one instance, every parameter mid-range but those `ranges` pin (low = high)."""
    fam = get_family(family)
    params = {p.name: (p.low + p.high) / 2 for p in fam.params}
    params.update({n: lo for n, lo, _ in map(parse_range, ranges)})
    spans = {**fam.default_ranges(), **{n: (lo, hi) for n, lo, hi in map(parse_range, ranges)}}
    write(InstanceSet(family=family, seed=0, ranges={k: Range(low=lo, high=hi) for k, (lo, hi) in spans.items()},
                      instances=[Instance(id=0, params=params)]), path)


@pytest.mark.parametrize("family,ranges,steps,reason", [
    # masses of 1e-300 kg: the cart's accelerations overflow float32 within a few steps
    ("cartpole", ["cart_mass=1e-300:1e-300", "pole_mass=1e-300:1e-300"], 2000,
     "the environment gave NaN or infinite observations after"),
    # a pole 1e300 m long: infinite states, then NaN weights; the env's part is named too
    ("cartpole", ["length=1e300:1e300"], 3000, "the environment had given NaN or infinite observations too"),
    # Box2D refuses the degenerate lander's shapes at the first reset
    ("lunarlander", ["scale=1e300:1e300"], 200, "the environment failed after 0 steps"),
])
def test_a_simulation_out_of_range_fails_with_its_reason(tmp_path, family, ranges, steps, reason):
    inst = tmp_path / "inst.json"
    args = ["sample-envs", family, "-n", "1", "--seed", "0", "-o", str(inst)]
    for r in ranges:
        args += ["--range", r]
    refused = run_cli(*args)
    assert refused.returncode == 2 and "no run could train there" in refused.stderr and not inst.exists()
    assert len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    # written by other means: transfer probes a target outside the family's ranges before any run
    written_by_hand(inst, family, ranges)
    proc = run_cli("transfer", "--instances", str(inst), "--target", "0", "--method", "mlp", "--timesteps",
                   str(steps), "--runs", str(tmp_path / "runs"), env={"COLUMNS": "1000"})
    assert proc.returncode == 2 and f"instance 0 of {inst}: at " in proc.stderr, proc.stderr
    assert f"(outside {family}'s ranges)" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "runs").exists()
    # the run itself is the last line of defence (for what 300 random steps do not reach): its reason
    # in one line, and no RuntimeWarning before it
    fam = get_family(family)
    target = read(inst).get(0)
    job = training.make_transfer_job(fam, target, "mlp", 1, resolve(fam, {}, steps), [], Zoo(tmp_path / "zoo"),
                                     tmp_path / "runs")
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("default")
        with pytest.raises(UserError) as e:
            training.run_transfer(job, lambda *a: None)
    assert reason in str(e.value) and "status failed" in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert not [w for w in seen if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in seen]


def test_runtime_warnings_of_a_run_are_shown_after_it_and_others_at_once():
    """A run that does not fail for them still shows them, once it is over; a bounded number."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with _runtime_warnings_held():
            for _ in range(HELD_WARNINGS + 50):
                warnings.warn("overflow encountered", RuntimeWarning)
            warnings.warn("a deprecation", DeprecationWarning)
            assert [str(w.message) for w in seen] == ["a deprecation"]
        assert len(seen) == 1 + HELD_WARNINGS and str(seen[-1].message) == "overflow encountered"


@pytest.mark.parametrize("ranges,fragment", [
    # either alone simulates (the other at its range's middle, 0.5 kg); both at their lows do not
    (["cart_mass=1e-300:1", "pole_mass=1e-300:1"], "at pole_mass=1e-300, cart_mass=1e-300 (the other parameters"),
    (["length=0.5:1e300"], "at length=5e+299 (the middle of its range) the simulation gives NaN or infinite"),
    # the middle of one range is what fails: named as such, not the other range's end
    (["length=0.5:0.6", "gravity=9.8:1e300"], "at length=0.55, gravity=5e+299 (the middles of their ranges)"),
])
def test_sample_envs_probes_the_ends_of_a_users_ranges(tmp_path, ranges, fragment):
    out = tmp_path / "inst.json"
    args = [a for r in ranges for a in ("--range", r)]
    proc = run_cli("sample-envs", "cartpole", "-n", "4", "-o", str(out), *args, env={"PYTHONWARNINGS": "default"})
    assert proc.returncode == 2 and fragment in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not out.exists(), proc.stderr
    # wide ranges a simulator survives are written as before (the paper's need no probe at all)
    run_cli("sample-envs", "cartpole", "-n", "4", "-o", str(out), "--range", "length=0.05:30",
            "--range", "cart_mass=0.01:100", check=True)
    assert out.exists()


def test_the_probe_is_one_line_on_a_pybullet_family_too(tmp_path):
    """gymnasium's passive checker warns about such states (UserWarning, in colour) before the probe's verdict."""
    out = tmp_path / "inst.json"
    proc = run_cli("sample-envs", "hopper", "-n", "2", "-o", str(out), "--range", "leg_length=1e300:1e300",
                   env={"PYTHONWARNINGS": "default"})
    assert proc.returncode == 2 and "at leg_length=1e+300 (the middle of its range)" in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not out.exists(), proc.stderr


PLUGIN_FAMILIES = """\
import dataclasses

import gymnasium as gym
import numpy as np

from multipolar_cli.envs import cartpole


def nan_gravity(env, params):
    \"\"\"A plugin's bug: whatever the parameters, gravity is NaN.\"\"\"
    env = cartpole.apply(env, params)
    env.unwrapped.gravity = float("nan")
    return env


class Padded(gym.ObservationWrapper):
    def __init__(self, env, n):
        super().__init__(env)
        box = env.observation_space
        self.n = n
        self.observation_space = gym.spaces.Box(np.append(box.low, np.zeros(n, np.float32)),
                                                np.append(box.high, np.ones(n, np.float32)), dtype=np.float32)

    def observation(self, obs):
        return np.append(obs, np.zeros(self.n, np.float32))


def padded(env, params):
    \"\"\"A long pole adds a sensor: the observation's size depends on a parameter.\"\"\"
    return Padded(cartpole.apply(env, params), int(params["length"] > 2.0))


NANCART = dataclasses.replace(cartpole.FAMILY, name="nancart", apply=nan_gravity)
NONE_APPLY = dataclasses.replace(cartpole.FAMILY, name="noneapply", apply=lambda env, params: None)
UNKNOWN_ID = dataclasses.replace(cartpole.FAMILY, name="unknownid", env_id="NoSuchCart-v9")
PADDED = dataclasses.replace(cartpole.FAMILY, name="padded", apply=padded)
"""


@pytest.fixture
def plugin_families(tmp_path) -> dict[str, str]:
    from multipolar_cli.envs import PLUGINS_VAR

    (tmp_path / "odd_families.py").write_text(PLUGIN_FAMILIES)
    inherited = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": os.pathsep.join(filter(None, (str(tmp_path), inherited))),
            PLUGINS_VAR: ",".join(f"odd_families:{n}" for n in ("NANCART", "NONE_APPLY", "UNKNOWN_ID", "PADDED"))}


def one_line_refusal(proc, fragment: str) -> None:
    assert proc.returncode == 2 and fragment in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_family_broken_at_its_own_middle_is_blamed_not_the_users_range(tmp_path, plugin_families):
    """The probe's failure at the given range is checked against the family's own middle: a plugin whose
    `apply` is broken is named as such, not the range the user gave."""
    out = tmp_path / "inst.json"
    proc = run_cli("sample-envs", "nancart", "-n", "2", "-o", str(out), "--range", "length=0.2:0.3",
                   env=plugin_families)
    one_line_refusal(proc, "nancart: the simulation gives NaN or infinite observations after 1 steps even at "
                           "the middle of the family's own ranges")
    assert "--range" not in proc.stderr and not out.exists()
    # a plugin's family is probed at its middle even without --range
    one_line_refusal(run_cli("sample-envs", "nancart", "-n", "2", "-o", str(out), env=plugin_families),
                     "even at the middle of the family's own ranges")
    assert not out.exists()
    # an instance inside its own ranges, written for the built-in family: train-source probes a plugin's anyway
    run_cli("sample-envs", "cartpole", "-n", "1", "-o", str(out), check=True)
    (tmp_path / "nan.json").write_text(out.read_text().replace('"family": "cartpole"', '"family": "nancart"'))
    one_line_refusal(run_cli("train-source", "--instances", str(tmp_path / "nan.json"), "--ids", "0", "--zoo",
                             str(tmp_path / "z"), "--timesteps", "256", env=plugin_families),
                     "instance 0 of " + str(tmp_path / "nan.json") + ": inside nancart's own ranges (the family, a "
                     "plugin, cannot simulate it) the simulation gives NaN or infinite observations after 1 steps")
    assert not (tmp_path / "z").exists()
    out.unlink()
    # the same range on the built-in family is written: the range itself was fine
    run_cli("sample-envs", "cartpole", "-n", "2", "-o", str(out), "--range", "length=0.2:0.3", check=True)
    assert out.exists()


def test_a_plugin_family_that_cannot_make_its_env_is_refused_before_anything_is_written(tmp_path, plugin_families):
    out = tmp_path / "inst.json"
    one_line_refusal(run_cli("sample-envs", "unknownid", "-n", "2", "-o", str(out), env=plugin_families),
                     "env family unknownid: gymnasium cannot make 'NoSuchCart-v9': NameNotFound")
    assert "gymnasium.register" in run_cli("envs", "check", "unknownid", env=plugin_families).stderr
    one_line_refusal(run_cli("envs", "check", "noneapply", env=plugin_families),
                     "env family noneapply: its apply returned None, not the gymnasium Env it was given")
    assert not out.exists()
    # an instances file made for the built-in family, relabelled: train-source refuses before the zoo exists
    run_cli("sample-envs", "cartpole", "-n", "1", "-o", str(out), check=True)
    (tmp_path / "odd.json").write_text(out.read_text().replace('"family": "cartpole"', '"family": "unknownid"'))
    one_line_refusal(run_cli("train-source", "--instances", str(tmp_path / "odd.json"), "--ids", "0", "--zoo",
                             str(tmp_path / "z"), "--timesteps", "256", env=plugin_families), "gymnasium cannot make")
    assert not (tmp_path / "z").exists()


def test_envs_check_fails_a_parameter_that_changes_the_observation_space(plugin_families):
    proc = run_cli("envs", "check", "padded", "--json", env=plugin_families)
    assert proc.returncode == 1, proc.stderr
    params = {p["name"]: p for p in json.loads(proc.stdout)["params"]}
    assert params["length"]["changes_spaces"].startswith("observation space Box(")
    assert all(p["changes_spaces"] is None and p["effective"] for n, p in params.items() if n != "length")
    plain = run_cli("envs", "check", "padded", env=plugin_families)
    assert "padded: check failed (changes the spaces: length)" in plain.stderr, plain.stderr


def test_every_command_that_uses_an_instance_outside_the_ranges_probes_it(tmp_path):
    inst = tmp_path / "inst.json"
    written_by_hand(inst, "cartpole", ["length=1e300:1e300"])
    for args in (["train-source", "--instances", str(inst), "--ids", "0", "--seeds", "1", "--zoo", str(tmp_path / "z"),
                  "--timesteps", "1000"],
                 ["sweep", "--instances", str(inst), "--targets", "0", "--methods", "mlp", "--seeds", "1",
                  "--runs", str(tmp_path / "r"), "--timesteps", "1000"],
                 ["zoo", "evaluate", "cartpole-i2-s1", "--instances", str(inst), "--target", "0"],
                 ["zoo", "import-sb3", str(tmp_path / "model.zip"), "--env", "cartpole", "--instance", str(inst),
                  "--id", "0", "--zoo", str(tmp_path / "z")]):  # refused before the model is read
        proc = run_cli(*args)
        assert proc.returncode == 2 and f"instance 0 of {inst}: at length=1e+300 (outside cartpole's ranges)" \
            in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "z").exists() and not (tmp_path / "r").exists()
    # inside the family's ranges nothing is probed: the paper's instances start as they did
    written_by_hand(inst, "cartpole", ["length=0.5:0.5"])
    assert run_cli("sweep", "--instances", str(inst), "--targets", "0", "--methods", "mlp", "--seeds", "1",
                   "--runs", str(tmp_path / "r"), "--timesteps", "1000", "--dry-run").returncode == 0
