"""Instances that validation admits (physically possible) but a simulator cannot survive: the run
fails with its reason in one line, not a traceback."""

from __future__ import annotations

import pytest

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
                   str(steps), "--runs", str(tmp_path / "runs"), env={"COLUMNS": "1000"})
    assert proc.returncode == 1  # a run failed, with its reason
    assert "Traceback" not in proc.stderr + proc.stdout
    failed = [line for line in (proc.stderr + proc.stdout).splitlines() if line.startswith("failed ")]
    assert len(failed) == 1 and reason in failed[0] and "status failed" in failed[0], proc.stderr + proc.stdout
