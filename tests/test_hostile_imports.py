"""Hostile artefacts that pass the cheap checks: an SB3 zip whose `data` nests JSON past the stack, and a
run's policy.safetensors edited and re-hashed (the hash has no key) to put other JSON types in its
metadata. Each is refused in one line with exit code 2, nothing written."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch as th
from safetensors import safe_open
from safetensors.torch import save_file
from stable_baselines3 import PPO

from multipolar_cli.deploy.target import MAX_META_DEPTH, load_target
from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import Instance
from multipolar_cli.errors import UserError
from multipolar_cli.training import jobs as training
from multipolar_cli.training.config import resolve
from multipolar_cli.zoo.sb3 import read_sb3_zip
from multipolar_cli.zoo.store import Zoo, save_source, tensors_hash
from tests.conftest import run_cli
from tests.test_cli import assert_user_error
from tests.test_sb3_import import rezip, train
from tests.test_sources_zoo import meta_for, random_actor

INSTANCES = str(Path(__file__).resolve().parents[1] / "zoo" / "instances" / "cartpole.json")
DEEP = "[" * 100_000  # 100 KB: well within every size cap


def test_sb3_zip_with_deeply_nested_data_is_refused_in_one_line(tmp_path):
    _, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    deep = rezip(zip_path, tmp_path / "deepdata.zip", {"data": DEEP.encode()})
    message = "SB3 model deepdata.zip: its data member nests JSON too deeply"
    with pytest.raises(UserError, match=message):
        read_sb3_zip(deep)
    proc = run_cli("zoo", "import-sb3", str(deep), "--env", "cartpole", "--default-instance",
                   "--zoo", str(tmp_path / "zoo"))
    assert_user_error(proc, message)
    assert not (tmp_path / "zoo").exists()
    runs = tmp_path / "runs"
    proc = run_cli("transfer", "--instances", INSTANCES, "--target", "8", "--sources", f"sb3:{deep}",
                   "--method", "multipolar", "--timesteps", "256", "--seed", "1", "--runs", str(runs))
    assert_user_error(proc, message)
    assert not list(runs.rglob("policy.safetensors"))


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished CartPole MULTIPOLAR run on two zoo sources, made as test_target makes its runs."""
    root = tmp_path_factory.mktemp("hostile-run")
    family = get_family("cartpole")
    cfg = resolve(family, {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 256)
    rng = np.random.default_rng(0)
    for i in range(2):
        save_source(root / "zoo", random_actor(rng), meta_for(family, {p.name: p.low for p in family.params}, cfg,
                                                              entry_id=f"src-{i}"))
    z = Zoo(root / "zoo")
    params = {p.name: p.low + 0.3 * (p.high - p.low) for p in family.params}
    job = training.make_transfer_job(family, Instance(id=5, params=params), "multipolar", 3, cfg,
                                     [z.load("src-0"), z.load("src-1")], z, root / "runs")
    return Path(training.run_transfer(job, lambda *a: None)["path"])


def tampered(run: Path, dst: Path, edit) -> Path:
    """A copy of `run` whose policy.safetensors `edit(meta, tensors)` changed, re-hashed as the loader checks."""
    shutil.copytree(run, dst)
    path = dst / "policy.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["multipolar"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    edit(meta, tensors)
    meta["content_hash"] = tensors_hash(tensors, meta)
    save_file(tensors, str(path), metadata={"multipolar": json.dumps(meta)})
    return dst


def nested(depth: int) -> list:
    v: list = []
    for _ in range(depth - 1):
        v = [v]
    return v


def first_source(**fields):
    return lambda m, t: m["sources"][0].update(fields)


def set_key(*keys, value):
    def edit(m, t):
        for k in keys[:-1]:
            m = m[k]
        m[keys[-1]] = value
    return edit


def add_tensors(**new):
    return lambda m, t: t.update({k: th.tensor(v, dtype=th.float64) for k, v in new.items()})


# name: (edit, what the one-line refusal says)
CASES = {
    "sources of strings": (set_key("sources", value=["x"]), "sources[0] is 'x', not an object"),
    "obs_norm a string": (set_key("obs_norm", value="x"), "obs_norm is 'x', not an object or null"),
    "sources an object": (set_key("sources", value={}), "sources is an object, not a list"),
    "content_hash a number": (first_source(content_hash=5), "sources[0].content_hash is 5, not a string"),
    "no pinned reference": (first_source(kind="file", pinned=None), "sources[0].pinned is null, not a string"),
    "id with a newline": (first_source(id="src-0\nsrc-1"), "sources[0].id holds control characters"),
    "id not an id": (first_source(id="../Src"), "sources[0].id '../Src' is not a valid id"),
    "target a string": (set_key("target", value="x"), "target is 'x', not an object"),
    "params a list": (set_key("target", "params", value=[1.0]), "target.params is a list, not an object"),
    "param NaN": (set_key("target", "params", "length", value=math.nan), "target.params.length is nan, not a"),
    "param a boolean": (set_key("target", "params", "length", value=True), "target.params.length is a boolean"),
    "param past float": (set_key("target", "params", "length", value=10**400), "not a finite number"),
    "param no simulator survives": (set_key("target", "params", "length", value=1e300),
                                    "the target instance: at length=1e+300 (outside cartpole's ranges) the simulation"),
    "physics a number": (set_key("target", "physics", value=5), "target.physics is 5, not a string"),
    "env a list": (set_key("env", value=["cartpole"]), "env is a list, not a string"),
    "name with an escape": (set_key("name", value="run\x1b]0;owned\x07"), "name holds control characters"),
    "env_id a number": (set_key("env_id", value=1), "env_id is 1, not a string"),
    "method unknown": (set_key("method", value="xx"), "unknown method 'xx'"),
    "net_arch past the weights": (set_key("hyperparameters", "net_arch", value=[4096] * 16),
                                  "its net_arch [4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096] needs"),
    "hyperparameters a list": (set_key("hyperparameters", value=[1]), "hyperparameters is a list, not an object"),
    "zoo a number": (set_key("zoo", value=3), "zoo is 3, not a string"),
    "negative clip": (set_key("obs_norm", value={"clip": -1.0}), "obs_norm.clip is not a positive finite number"),
    "epsilon a string": (set_key("obs_norm", value={"epsilon": "x"}), "obs_norm.epsilon is not a positive finite"),
    "deep extra field": (set_key("extra", value=nested(200)), f"nested more than {MAX_META_DEPTH} levels deep"),
    "mean without var": (add_tensors(**{"obs_norm.mean": [0.0] * 4}), "are not the observation's statistics"),
    "statistics of 3": (add_tensors(**{"obs_norm.mean": [0.0] * 3, "obs_norm.var": [1.0] * 3}),
                        "are not the observation's statistics"),
    "negative var": (add_tensors(**{"obs_norm.mean": [0.0] * 4, "obs_norm.var": [-1.0] * 4}),
                     "are not the observation's statistics"),
}


def test_a_rehashed_copy_loads_as_the_run(run, tmp_path):
    """So the refusals below are the checks', not the hash's."""
    copy = tampered(run, tmp_path / "copy", lambda m, t: m.update(note="re-hashed"))
    obs = np.zeros((3, 4), np.float32)
    np.testing.assert_array_equal(load_target(copy).act(obs), load_target(run).act(obs))


@pytest.mark.parametrize("case", list(CASES))
def test_tampered_run_metadata_is_refused_naming_the_file(run, tmp_path, case):
    edit, fragment = CASES[case]
    bad = tampered(run, tmp_path / "run", edit)
    with pytest.raises(UserError) as e:
        load_target(bad)
    message = str(e.value)
    assert message.startswith(str(bad / "policy.safetensors")) and fragment in message, message
    assert "\n" not in message


def test_metadata_nested_past_the_stack_is_refused(run, tmp_path):
    bad = tmp_path / "run"
    shutil.copytree(run, bad)
    path = bad / "policy.safetensors"
    with safe_open(str(path), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(path), metadata={"multipolar": DEEP})
    with pytest.raises(UserError, match="is not a readable target policy") as e:
        load_target(bad)
    assert "\n" not in str(e.value)
    bad = tampered(run, tmp_path / "version", set_key("format_version", value="1\n2"))
    with pytest.raises(UserError, match="of format '1\\\\n2'"):  # a file's string, quoted on one line
        load_target(bad)


def test_cli_export_and_evaluate_refuse_a_tampered_run_in_one_line(run, tmp_path):
    sources = tampered(run, tmp_path / "sources", set_key("sources", value=["x"]))
    out = tmp_path / "x.onnx"
    assert_user_error(run_cli("export", str(sources), "-o", str(out)),
                      f"{sources / 'policy.safetensors'}: malformed metadata, sources[0] is 'x'")
    assert not out.exists()
    norm = tampered(run, tmp_path / "norm", set_key("obs_norm", value="x"))
    assert_user_error(run_cli("evaluate", str(norm), "--episodes", "1"),
                      f"{norm / 'policy.safetensors'}: malformed metadata, obs_norm is 'x'")


def test_a_run_naming_code_imports_it_only_with_trust_code(run, tmp_path, monkeypatch):
    """The hash has no key: a stranger's run folder can name any module. Nothing is imported unless asked."""
    code = tmp_path / "code"
    code.mkdir()
    marker = tmp_path / "imported"
    (code / "planted_module.py").write_text(f"open({str(marker)!r}, 'w').close()\nCONTROLLER = 1\n")
    bad = tampered(run, tmp_path / "run", first_source(kind="py", pinned="py:planted_module:CONTROLLER"))
    env = {"PYTHONPATH": os.pathsep.join([str(code), str(Path(__file__).resolve().parents[1])])}
    assert_user_error(run_cli("evaluate", str(bad), "--episodes", "1", env=env),
                      "source src-0 of this run is Python code (src-0, imported as py:planted_module:CONTROLLER)")
    out = tmp_path / "x.onnx"
    assert_user_error(run_cli("export", str(bad), "-o", str(out), env=env),
                      "source src-0 is a Python controller (src-0, imported as py:planted_module:CONTROLLER), "
                      "not MLP data")
    monkeypatch.syspath_prepend(str(code))  # importable here too: only the refusal keeps it out
    spaced = tampered(run, tmp_path / "spaced", first_source(kind="file", pinned=" py:planted_module:CONTROLLER"))
    for folder in (bad, spaced):
        with pytest.raises(UserError, match="is Python code"):
            load_target(folder)
    assert not marker.exists() and not out.exists()
    # asked to, it imports the module (which is not a controller: refused after, in one line)
    assert_user_error(run_cli("evaluate", str(bad), "--episodes", "1", "--trust-code", env=env),
                      "planted_module:CONTROLLER is a int, not a multipolar_cli.zoo.controllers.Controller")
    assert marker.exists()
