"""Instances that validation admits (physically possible) but a simulator cannot survive: the run
fails with its reason in one line, not a traceback."""

from __future__ import annotations

import warnings

import pytest

from multipolar_cli.training.jobs import HELD_WARNINGS, _runtime_warnings_held

from tests.conftest import run_cli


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
    run_cli(*args, check=True)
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
