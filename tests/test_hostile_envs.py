"""Instances a simulator cannot survive: `sample-envs` refuses ranges that reach them, in one line, and an
instances file written by other means fails its run with the reason in one line, not a traceback."""

from __future__ import annotations

import warnings

import pytest

from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import Instance, InstanceSet, Range, parse_range, write
from multipolar_cli.training.jobs import HELD_WARNINGS, _runtime_warnings_held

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
    written_by_hand(inst, family, ranges)  # as a user's own script might: the run is the last line of defence
    proc = run_cli("transfer", "--instances", str(inst), "--target", "0", "--method", "mlp", "--timesteps",
                   str(steps), "--runs", str(tmp_path / "runs"), env={"COLUMNS": "1000", "PYTHONWARNINGS": "default"})
    assert proc.returncode == 1  # a run failed, with its reason
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "RuntimeWarning" not in proc.stderr + proc.stdout  # NumPy's overflow warnings say it before, in 2 lines
    failed = [line for line in (proc.stderr + proc.stdout).splitlines() if line.startswith("failed ")]
    assert len(failed) == 1 and reason in failed[0] and "status failed" in failed[0], proc.stderr + proc.stdout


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
