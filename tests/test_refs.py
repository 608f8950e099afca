"""Source references: zoo ids, files and Python controllers (py:, plugin:) in one --sources list."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from multipolar_cli.errors import UserError
from multipolar_cli.envs import get_family
from multipolar_cli.envs.check import at, observation_batch
from multipolar_cli.zoo.controllers import PREFLIGHT_ROWS, Controller, ControllerError, preflight
from multipolar_cli.zoo.refs import rebuild, resolve, resolve_all
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.zoo.store import Zoo
from tests.conftest import run_cli
from tests.test_sources_zoo import random_actor

pytestmark = pytest.mark.xdist_group("test_refs")  # on one xdist worker: its module-scoped fixtures, made once

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "multipolar-controllers"


def right_if_falling_right(obs: np.ndarray) -> np.ndarray:
    return (obs[:, 2] > 0).astype(np.int64)


FALLING = Controller("falling", family="cartpole", act=right_if_falling_right, observation_shape=(4,),
                     action_space=spaces.Discrete(2))
NOT_A_CONTROLLER = 42


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory) -> Path:
    """The example controller package, installed for real (pip) into a folder of its own."""
    target = tmp_path_factory.mktemp("plugin")
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index", "--target",
                    str(target), str(EXAMPLE)], check=True, capture_output=True)
    return target


def env_with(*paths: Path) -> dict:
    return {"PYTHONPATH": os.pathsep.join([*map(str, paths), os.environ.get("PYTHONPATH", ""),
                                           str(Path(__file__).resolve().parents[1])])}


def test_bank_calls_a_controller_beside_stacked_mlps(rng):
    mlps = [random_actor(rng) for _ in range(2)]
    bank = SourceBank([mlps[0], FALLING, mlps[1]])
    obs = rng.normal(size=(50, 4))
    a = bank(obs)
    assert a.shape == (50, 3, 2)
    np.testing.assert_array_equal(a[:, 1], np.eye(2)[(obs[:, 2] > 0).astype(int)])
    np.testing.assert_array_equal(a[:, [0, 2]], SourceBank(mlps)(obs))


def test_controller_outputs_are_checked(rng):
    bad = Controller("bad", family="cartpole", act=lambda o: np.full(len(o), 5), observation_shape=(4,),
                     action_space=spaces.Discrete(2))
    with pytest.raises(ControllerError, match="controller bad returned an action outside 0..1"):
        SourceBank([bad])(rng.normal(size=(3, 4)))
    box = Controller("box", family="lunarlander", act=lambda o: np.full((len(o), 2), 7.0), observation_shape=(8,),
                     action_space=spaces.Box(-1, 1, (2,)))
    np.testing.assert_array_equal(SourceBank([box])(rng.normal(size=(3, 8))), np.ones((3, 1, 2)))  # clipped


def _stateful():
    calls = []

    def act(obs):
        calls.append(1)
        return np.full(len(obs), len(calls) % 2)
    return act


def _cartpole_controller(act, box: bool = False) -> Controller:
    space = spaces.Box(-1, 1, (1,)) if box else spaces.Discrete(2)
    return Controller("c", family="cartpole", act=act, observation_shape=(4,), action_space=space)


def _raise(obs):
    raise RuntimeError("encoder offline\nsecond line")


def _mutate(obs):
    obs[0, 0] = 0.0
    return right_if_falling_right(obs)


@pytest.mark.parametrize("act,box,fragment", [
    (_raise, False, "controller c failed: RuntimeError: encoder offline"),
    (lambda o: None, False, "controller c returned None for 8 observations"),
    (lambda o: 1, False, "controller c returned an array of shape () for 8 observations, not (8,)"),
    (lambda o: np.ones((len(o), 2), int), False, "returned an array of shape (8, 2) for 8 observations, not (8,)"),
    (lambda o: np.array(["left"] * len(o)), False, "returned values of dtype <U4 (not numbers)"),
    (lambda o: np.full(len(o), 0.5), False, "returned non-integer discrete actions"),
    (lambda o: np.full((len(o), 1), 1j), True, "returned complex numbers"),
    (lambda o: np.full((len(o), 1), np.nan), True, "returned a NaN or infinite action"),
    (_mutate, False, "assignment destination is read-only (its observations are read-only"),
    (_stateful(), False, "controller c is not deterministic: two calls on the same 8 observations"),
    (lambda o: np.full(len(o), int(len(o) > 1)), False, "acts on observation 0 alone differently than within a batch"),
])
def test_a_controller_is_tried_on_real_observations_before_it_acts(act, box, fragment):
    family = get_family("cartpole")
    env = family.make(at(family, 0.5))
    obs = observation_batch(env, PREFLIGHT_ROWS)
    env.close()
    assert obs.shape == (PREFLIGHT_ROWS, 4) and len(np.unique(obs, axis=0)) == PREFLIGHT_ROWS
    with pytest.raises(ControllerError) as e:
        preflight(_cartpole_controller(act, box), obs)
    assert fragment in str(e.value) and "\n" not in str(e.value)


def test_good_controllers_pass_the_preflight_and_nan_observations_blame_the_env(rng):
    family = get_family("cartpole")
    env = family.make(at(family, 0.5))
    obs = observation_batch(env, PREFLIGHT_ROWS)
    env.close()
    w1, w2 = rng.normal(size=(4, 256)).astype(np.float32), rng.normal(size=(256, 1)).astype(np.float32) / 16
    for act, box in [(right_if_falling_right, False), (lambda o: o[:, 2] > 0, False),  # bools
                     (lambda o: (o[:, 2:3] > 0).astype(np.int32), False),  # (N, 1) int32
                     (lambda o: o[:, 2] * 10.0, True),  # (N,) for D = 1, clipped
                     (lambda o: np.full((len(o), 1), 1e300), True),  # finite in float64: the bound, not inf
                     # a float32 MLP: BLAS rounds a batch and a single row differently, within the tolerance
                     (lambda o: np.tanh(np.tanh(o.astype(np.float32) @ w1) @ w2), True)]:
        preflight(_cartpole_controller(act, box), obs)
    np.testing.assert_array_equal(_cartpole_controller(lambda o: np.full((len(o), 1), 1e300), True).actions(obs),
                                  np.ones((PREFLIGHT_ROWS, 1), np.float32))
    nan = obs.copy()
    nan[3, 0] = np.nan
    with pytest.raises(UserError) as e:  # NaN states make any controller fail: the simulation's fault
        _cartpole_controller(lambda o: np.full(len(o), 0.5)).actions(nan)
    assert not isinstance(e.value, ControllerError) and str(e.value).startswith(
        "the environment gave NaN or infinite observations (controller c then returned non-integer discrete")


def test_rpl_is_not_refused_for_a_source_it_does_not_use(tiny_zoo):
    from multipolar_cli.envs.instances import read
    from multipolar_cli.training.jobs import check_sources

    family = get_family("cartpole")
    target = read(tiny_zoo["cartpole"]).get(5)
    good, = resolve("cartpole-i0-s1", Zoo(tiny_zoo["zoo"]), family)
    broken, = resolve("py:tests.test_refs:FLAKY", Zoo(tiny_zoo["zoo"]), family)
    os.environ["FLAKY_BROKEN"] = "1"
    try:
        check_sources(family, target, [good, broken], "rpl")
        with pytest.raises(ControllerError, match="controller flaky failed"):
            check_sources(family, target, [good, broken], "multipolar")
    finally:
        del os.environ["FLAKY_BROKEN"]


def _flaky(obs):
    """Breaks, or swaps its actions (as an edit to a module it imports would), as the environment says."""
    if os.environ.get("FLAKY_BROKEN"):
        _raise(obs)
    return 1 - right_if_falling_right(obs) if os.environ.get("FLAKY_SWAPPED") else right_if_falling_right(obs)


FLAKY = Controller("flaky", family="cartpole", observation_shape=(4,), action_space=spaces.Discrete(2), act=_flaky)


_SLOW_CALLS = []


def _slow_at_first(obs):
    """Takes SLOW_SLEEP seconds on its first call (the preflight's), as a hanging controller would."""
    if not _SLOW_CALLS:
        time.sleep(float(os.environ.get("SLOW_SLEEP", "0")))
    _SLOW_CALLS.append(len(obs))
    return right_if_falling_right(obs)


SLOW = Controller("slow", family="cartpole", observation_shape=(4,), action_space=spaces.Discrete(2),
                  act=_slow_at_first)
if os.environ.get("SLOW_AFTER"):  # the CLI's process imports this module for SLOW: a shorter wait
    import multipolar_cli.zoo.controllers as _controllers

    _controllers.SLOW_SECONDS = float(os.environ["SLOW_AFTER"])


def test_a_controller_that_does_not_return_is_named_while_it_is_waited_for(tiny_zoo, tmp_path):
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--sources",
                   "py:tests.test_refs:SLOW", "--timesteps", "128", "--set", "n_envs=2", "--set", "n_steps=64",
                   "--set", "batch_size=64", "--zoo", str(tiny_zoo["zoo"]), "--runs", str(tmp_path / "runs"),
                   env={"SLOW_AFTER": "0.2", "SLOW_SLEEP": "1.5"})
    assert proc.returncode == 0, proc.stderr
    warned = [l for l in proc.stderr.splitlines() if "has not returned" in l]
    assert warned == ["warning: controller slow has not returned after 0.2 s on 8 observation(s) of the target "
                      "env; still waiting (Ctrl-C stops)"], proc.stderr
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--sources",
                   "py:tests.test_refs:SLOW", "--timesteps", "128", "--set", "n_envs=2", "--set", "n_steps=64",
                   "--set", "batch_size=64", "--zoo", str(tiny_zoo["zoo"]), "--runs", str(tmp_path / "runs"),
                   env={"SLOW_AFTER": "0.5", "SLOW_SLEEP": "0"})
    assert proc.returncode == 0 and "has not returned" not in proc.stderr, proc.stderr  # in time: no word


def test_a_failing_controller_is_one_line_before_training_and_in_evaluate(tiny_zoo, tmp_path):
    runs = tmp_path / "runs"
    args = ["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "5", "--sources",
            "cartpole-i0-s1,py:tests.test_refs:FLAKY", "--timesteps", "256", "--set", "n_envs=2", "--set",
            "n_steps=64", "--set", "batch_size=64", "--zoo", str(tiny_zoo["zoo"]), "--runs", str(runs)]
    broken = {"FLAKY_BROKEN": "1"}
    proc = run_cli(*args, env=broken)
    assert proc.returncode == 2 and proc.stderr.strip() == \
        "error: controller flaky failed: RuntimeError: encoder offline", proc.stderr
    assert not runs.exists()  # refused before any run folder
    run_cli(*args, check=True)
    run = next(runs.glob("cartpole-multipolar-k2-i5-*"))
    proc = run_cli("evaluate", str(run), "--episodes", "1", "--trust-code", env=broken)
    assert proc.returncode == 2 and proc.stderr.strip() == \
        "error: controller flaky failed: RuntimeError: encoder offline", proc.stderr
    assert run_cli("evaluate", str(run), "--episodes", "1", "--trust-code").returncode == 0
    # its module is unchanged, but it acts otherwise: the actions the run recorded tell
    tried = json.loads((run / "config.json").read_text())["sources"][1]["tried_on"]
    assert len(tried["observations"]) == len(tried["actions"]) == PREFLIGHT_ROWS and tried["dtype"] == "float32"
    proc = run_cli("evaluate", str(run), "--episodes", "1", "--trust-code", env={"FLAKY_SWAPPED": "1"})
    assert proc.returncode == 2 and "source flaky (py:tests.test_refs:FLAKY) acts differently than when this run " \
        "was trained, on the 8 observations it recorded: its code, or a module it imports, changed" \
        in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_controller_is_evaluated_on_the_stock_env_unless_given_a_target(tiny_zoo):
    from multipolar_cli.deploy.evaluate import compare

    proc = run_cli("zoo", "evaluate", "py:tests.test_refs:FALLING", "--episodes", "2", "--json", check=True)
    (row,) = json.loads(proc.stdout)
    assert row["evaluated_on"] == "stock env"
    family = get_family("cartpole")
    assert row["source_mean"] == compare(family, family.default_params(), FALLING, 2, 0)["source"]["mean"]
    proc = run_cli("zoo", "evaluate", "py:tests.test_refs:FALLING", "--episodes", "2", "--json", "--instances",
                   str(tiny_zoo["cartpole"]), "--target", "5", check=True)
    assert json.loads(proc.stdout)[0]["evaluated_on"] == "instance 5"


def test_py_reference_records_its_code_identity():
    s, = resolve("py:tests.test_refs:FALLING")
    assert s.kind == "py" and s.id == "falling" and s.meta.instance is None
    rec = s.record()
    assert rec["pinned"] == "py:tests.test_refs:FALLING" and len(rec["provenance"]["module_sha256"]) == 64
    with pytest.raises(UserError, match="is Python code"):  # a record is data: code only when trusted
        rebuild([rec], Zoo(), None)
    again, = rebuild([rec], Zoo(), None, trust_code=True)
    assert again.actor is FALLING
    with pytest.raises(UserError, match="not the one this run was trained with"):
        rebuild([{**rec, "content_hash": "sha256:" + "0" * 64}], Zoo(), None, trust_code=True)


@pytest.mark.parametrize("ref,fragment", [
    ("py:tests.test_refs:NOT_A_CONTROLLER", "not a multipolar_cli.zoo.controllers.Controller"),
    ("py:no_such_module_here:X", "cannot import"),
    ("py:tests.test_refs", "expected py:package.module:NAME"),
    ("plugin:no-such-controller", "no controller"),
    ("ftp:x", "unknown kind"),
    ("hf:not a repo", "expected hf:ORG/REPO"),
    ("/no/such/file.safetensors", "does not exist"),
])
def test_bad_references_are_one_line_errors(ref, fragment):
    with pytest.raises(UserError, match=fragment):
        resolve_all([ref])


def test_a_file_reference_is_fully_checked(tiny_zoo, tmp_path):
    src = tiny_zoo["zoo"] / "cartpole-i1-s1.safetensors"
    s, = resolve(str(src))
    assert s.kind == "file" and s.id == "cartpole-i1-s1" and s.pinned == str(src.absolute())
    bad = tmp_path / "cartpole-i1-s1.safetensors"
    data = bytearray(src.read_bytes())
    data[-3] ^= 0xFF  # a flipped weight bit
    bad.write_bytes(bytes(data))
    with pytest.raises(UserError, match="content hash mismatch"):
        resolve(str(bad))


def test_transfer_mixes_a_zoo_source_a_file_and_an_installed_controller_plugin(tiny_zoo, tmp_path, plugin_path):
    env = {**os.environ, **env_with(plugin_path), "COLUMNS": "200"}
    runs = tmp_path / "runs"
    zoo_file = tiny_zoo["zoo"] / "cartpole-i1-s1.safetensors"
    args = [sys.executable, "-m", "multipolar_cli", "transfer", "--instances", str(tiny_zoo["cartpole"]),
            "--target", "5", "--sources", f"cartpole-i0-s1,{zoo_file},plugin:cartpole-pd", "--method", "multipolar",
            "--timesteps", "256", "--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64",
            "--zoo", str(tiny_zoo["zoo"]), "--runs", str(runs)]
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    run = next(runs.glob("cartpole-multipolar-k3-i5-*"))
    records = json.loads((run / "config.json").read_text())["sources"]
    assert [r["kind"] for r in records] == ["zoo", "file", "py"]
    assert records[2]["ref"] == "plugin:cartpole-pd" and records[2]["provenance"]["package"] == "multipolar-controllers"
    assert records[2]["provenance"]["version"] == "0.1.0"
    evaluate = [sys.executable, "-m", "multipolar_cli", "evaluate", str(run), "--episodes", "1"]
    # a run folder is data: the controller it names is imported only when the user says so
    refused = subprocess.run(evaluate, env=env, capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, refused.stderr
    assert "source cartpole-pd of this run is Python code (plugin:cartpole-pd, imported as py:" in refused.stderr
    assert "--trust-code" in refused.stderr
    ev = subprocess.run([*evaluate, "--trust-code"], env=env, capture_output=True, text=True, timeout=600)
    assert ev.returncode == 0, ev.stderr
    # without the plugin installed the run cannot be rebuilt, and says why in one line
    gone = run_cli("evaluate", str(run), "--episodes", "1", "--trust-code")
    assert gone.returncode == 2 and "plugin:cartpole-pd" in gone.stderr
    assert len(gone.stderr.strip().splitlines()) == 1


def test_zoo_evaluate_takes_a_controller_on_a_target(tiny_zoo, plugin_path):
    env = {**os.environ, **env_with(plugin_path), "COLUMNS": "200"}
    proc = subprocess.run([sys.executable, "-m", "multipolar_cli", "zoo", "evaluate", "plugin:cartpole-pd",
                           "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--episodes", "2", "--json"],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    row, = json.loads(proc.stdout)
    assert row["id"] == "cartpole-pd" and row["source_mean"] > row["random_mean"]
    stock = subprocess.run([sys.executable, "-m", "multipolar_cli", "zoo", "evaluate", "plugin:cartpole-pd"],
                           env=env, capture_output=True, text=True, timeout=600)
    assert stock.returncode == 0 and "stock env" in stock.stdout, stock.stderr  # no instance of its own
