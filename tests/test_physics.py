"""CartPole's physics as a recorded choice: the original code's cached masses, refused when mixed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import read, sample
from tests.conftest import run_cli

pytestmark = pytest.mark.xdist_group("test_physics")  # on one xdist worker: the module's rollouts, made once

CARTPOLE = get_family("cartpole")


def rollout(physics: str, params: dict, n: int = 40) -> np.ndarray:
    env = CARTPOLE.make(params, physics)
    obs, _ = env.reset(seed=3)
    traj = [obs]
    for t in range(n):
        obs, _, terminated, truncated, _ = env.step(t % 3 == 0)
        traj.append(obs)
        if terminated or truncated:
            break
    return np.asarray(traj)


@pytest.mark.parametrize("param", ["cart_mass", "pole_mass", "length"])
def test_original_physics_ignores_exactly_what_the_authors_code_ignored(param):
    base = CARTPOLE.default_params()
    changed = {**base, param: CARTPOLE.param(param).high}
    correct_a, correct_b = rollout("correct", base), rollout("correct", changed)
    original_a, original_b = rollout("original", base), rollout("original", changed)
    n = min(len(correct_a), len(correct_b))
    assert not np.allclose(correct_a[:n], correct_b[:n]), f"{param} must act under the correct physics"
    n = min(len(original_a), len(original_b))
    if param == "cart_mass":  # total_mass and polemass_length stay cached: the cart's mass never acts
        np.testing.assert_array_equal(original_a, original_b)
    else:  # the pole's mass still acts in the denominator, the length in thetaacc
        assert not np.allclose(original_a[:n], original_b[:n])
    # at the stock parameters the two physics are the same cart-pole
    np.testing.assert_array_equal(original_a, correct_a)


def test_physics_is_stored_in_the_instance_file_and_keeps_the_draws(tmp_path):
    a, b = sample("cartpole", 5, 4), sample("cartpole", 5, 4, physics="original")
    assert [i.params for i in a.instances] == [i.params for i in b.instances]
    assert b.physics == "original" and all(i.physics == "original" for i in b.instances)
    assert a.instances[0].key("cartpole") != b.instances[0].key("cartpole")  # other dynamics, other key
    path = tmp_path / "o.json"
    assert run_cli("sample-envs", "cartpole", "-n", "3", "--physics", "original", "-o", str(path)).returncode == 0
    data = json.loads(path.read_text())
    assert data["physics"] == "original" and "physics" not in data["instances"][0]  # once per file
    assert read(path).get(1).physics == "original"
    bad = run_cli("sample-envs", "acrobot", "-n", "3", "--physics", "original", "-o", str(tmp_path / "x.json"))
    assert bad.returncode == 2 and "no physics 'original'" in bad.stderr and not (tmp_path / "x.json").exists()
    data["instances"][0]["physics"] = "correct"  # an instance that contradicts its file
    path.write_text(json.dumps(data))
    proc = run_cli("transfer", "--instances", str(path), "--target", "0", "--method", "mlp", "--timesteps", "64")
    assert proc.returncode == 2 and "physics" in proc.stderr


def test_envs_lists_the_physics_variants():
    text = run_cli("envs", check=True).stdout
    assert "--physics original" in text and "cached" in text
    data = json.loads(run_cli("envs", "--json", check=True).stdout)
    cartpole = next(f for f in data if f["env"] == "cartpole")
    assert set(cartpole["physics"]) == {"correct", "original"}


@pytest.fixture(scope="module")
def two_physics(tmp_path_factory):
    root = tmp_path_factory.mktemp("physics")
    zoo, orig, corr = root / "zoo", root / "orig.json", root / "corr.json"
    run_cli("sample-envs", "cartpole", "-n", "4", "--seed", "5", "--physics", "original", "-o", str(orig), check=True)
    run_cli("sample-envs", "cartpole", "-n", "4", "--seed", "5", "-o", str(corr), check=True)
    tiny = ["--timesteps", "256", "--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64", "--zoo", str(zoo)]
    run_cli("train-source", "--instances", str(orig), "--ids", "0,1", *tiny, check=True)
    run_cli("train-source", "--instances", str(corr), "--ids", "0", *tiny, check=True)
    return {"root": root, "zoo": zoo, "orig": orig, "corr": corr}


def test_sources_under_one_physics_are_refused_for_targets_under_the_other(two_physics):
    z = two_physics["zoo"]
    shown = json.loads(run_cli("zoo", "show", "cartpole-original-i0-s1", "--zoo", str(z), check=True).stdout)
    assert shown["instance"]["physics"] == "original"
    listed = run_cli("zoo", "list", "--zoo", str(z), check=True).stdout
    assert "original" in listed and "correct" in listed
    common = ["--target", "3", "--method", "multipolar", "--timesteps", "128", "--set", "n_envs=2", "--set",
              "n_steps=64", "--set", "batch_size=64", "--zoo", str(z), "--runs", str(two_physics["root"] / "runs")]
    mixed = run_cli("transfer", "--instances", str(two_physics["orig"]), "--sources",
                    "cartpole-original-i0-s1,cartpole-i0-s1", *common)
    assert mixed.returncode == 2 and "--mix-physics" in mixed.stderr
    assert len(mixed.stderr.strip().splitlines()) == 1 and not (two_physics["root"] / "runs").exists()
    run_cli("transfer", "--instances", str(two_physics["orig"]), "--sources", "cartpole-original-i0-s1,cartpole-i0-s1",
            "--mix-physics", *common, check=True)
    run = next((two_physics["root"] / "runs").glob("cartpole-multipolar-k2-i3-*"))
    config = json.loads((run / "config.json").read_text())
    assert config["target"]["physics"] == "original"
    # the sweep draws from the targets' physics only: two original sources, never the correct one
    plan = run_cli("sweep", "--instances", str(two_physics["orig"]), "--targets", "3", "--methods", "multipolar",
                   "--k", "2", "--source-sets", "1", "--seeds", "1", "--zoo", str(z), "--dry-run", check=True).stdout
    assert "cartpole-original-i0-s1" in plan and "cartpole-original-i1-s1" in plan and "cartpole-i0-s1" not in plan
    # the same parameters under the other physics are not the target's own instance
    own = run_cli("transfer", "--instances", str(two_physics["corr"]), "--target", "1", "--sources",
                  "cartpole-original-i1-s1", "--mix-physics", *common[2:])
    assert own.returncode == 0, own.stderr
