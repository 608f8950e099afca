"""`multipolar export`: a trained target as one ONNX graph acts as `load_target(...).act` in onnxruntime."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
from gymnasium import spaces
import pytest

from multipolar_cli import __version__
from multipolar_cli.deploy.onnx_export import OnnxPolicy, export, export_target, probe_observations
from multipolar_cli.deploy.target import load_target
from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import Instance, read
from multipolar_cli.errors import UserError
from multipolar_cli.training import jobs as training
from multipolar_cli.training.config import resolve
from multipolar_cli.zoo.controllers import Controller
from multipolar_cli.zoo.sources import SourceActor, SourceBank
from multipolar_cli.zoo.store import Zoo, save_source
from tests.conftest import run_cli
from tests.test_sources_zoo import meta_for, random_actor, trained

pytestmark = pytest.mark.xdist_group("test_onnx_export")  # on one xdist worker: the module's exported targets, made once

PPO_TINY = {"n_envs": 2, "n_steps": 32, "batch_size": 64}
# name: (env, method, sources, overrides, steps)
CASES = {
    # tiny_zoo's trained sources with a hand-made linear rule (no hidden layer) among them: two stacked
    # groups, put back into source order inside the graph; one source of the first group has its own
    # observation statistics, the others none
    "cartpole-multipolar": ("cartpole", "multipolar", ["cartpole-i0-s1", "linear", "cartpole-i1-s1", "cartpole-normed",
                                                       "cartpole-i2-s1"], PPO_TINY, 256),
    "cartpole-a2t": ("cartpole", "a2t", ["cartpole-i0-s1", "cartpole-i1-s1", "cartpole-i2-s1", "cartpole-i3-s1"],
                     PPO_TINY, 256),
    # the source's and the target's own VecNormalize statistics
    "acrobot-multipolar": ("acrobot", "multipolar", ["acrobot-i0-s1", "acrobot-rand"], PPO_TINY, 256),
    "hopper-multipolar": ("hopper", "multipolar", ["hopper-trained", "hopper-rand"], PPO_TINY, 256),  # Gaussian, clip
    "lunarlander-multipolar": ("lunarlander", "multipolar", ["lander-trained", "lander-rand"],
                               {"learning_starts": 20}, 80),  # SAC: pre-tanh head, tanh rescale
    "hopper-mlp": ("hopper", "mlp", [], PPO_TINY, 128),
}


@pytest.fixture(scope="module")
def zoo(tiny_zoo, tmp_path_factory):
    """tiny_zoo's CartPole and Acrobot sources, a linear CartPole rule, and tiny Hopper and LunarLander
    sources (one trained with the env's preset, one random with its own statistics, per env)."""
    root = tmp_path_factory.mktemp("onnxzoo") / "zoo"
    root.mkdir()
    for i in [*tiny_zoo["sources"], tiny_zoo["acrobot_source"]]:
        shutil.copy(Zoo(tiny_zoo["zoo"]).path(i), root)
    rng = np.random.default_rng(5)

    def add(env, entry_id, actor, cfg, algorithm):
        family = get_family(env)
        meta = meta_for(family, {p.name: p.low for p in family.params}, cfg, entry_id=entry_id)
        meta["algorithm"] = algorithm
        save_source(root, actor, meta)

    cartpole = get_family("cartpole")
    gains = np.array([0.05, 0.1, 1.0, 0.5], dtype=np.float32)
    add("cartpole", "linear", SourceActor([np.stack([-gains, gains])], [np.zeros(2, np.float32)], "tanh", "argmax"),
        resolve(cartpole), "handmade")
    add("cartpole", "cartpole-normed", random_actor(rng, hidden=(64, 64)), resolve(cartpole), "ppo")
    acrobot = get_family("acrobot")
    add("acrobot", "acrobot-rand", random_actor(rng, obs_dim=6, d=3, hidden=(16,)), resolve(acrobot), "ppo")
    for env, name, steps, overrides, output in [
        ("hopper", "hopper", 256, {"n_envs": 2, "n_steps": 128, "batch_size": 64}, "clip"),
        ("lunarlander", "lander", 150, {"learning_starts": 50}, "tanh"),
    ]:
        family, cfg, _, model = trained(env, steps=steps, **overrides)
        actor = training.deterministic_actor(model, cfg)
        add(env, f"{name}-trained", actor, cfg, family.algorithm)
        add(env, f"{name}-rand", random_actor(rng, obs_dim=actor.obs_dim, d=actor.action_dim, hidden=(16, 16),
                                              output=output, act="relu"), cfg, family.algorithm)
    return root


@pytest.fixture(scope="module")
def runs(zoo, tiny_zoo, tmp_path_factory):
    """Trained target run folders, trained on first use (through training.jobs, as `transfer` does)."""
    out = tmp_path_factory.mktemp("onnxruns")
    done: dict[str, str] = {}

    def get(case: str) -> str:
        if case not in done:
            env, method, ids, overrides, steps = CASES[case]
            family = get_family(env)
            if env in ("cartpole", "acrobot"):  # an instance no source was trained on
                target = read(tiny_zoo[env]).get(4 if env == "cartpole" else 1)
            else:
                target = Instance(id=5, params={p.name: p.low + 0.3 * (p.high - p.low) for p in family.params})
            z = Zoo(zoo)
            job = training.make_transfer_job(family, target, method, 1, resolve(family, overrides, steps),
                                             [z.load(i) for i in ids], z, out)
            done[case] = training.run_transfer(job, lambda *a: None)["path"]
        return done[case]

    return get


@pytest.mark.parametrize("case", list(CASES))
def test_exported_graph_acts_as_the_target(runs, tmp_path, case):
    run = runs(case)
    path = export(run, tmp_path / "policy.onnx")
    target = load_target(run)
    obs = probe_observations(target, 1000, seed=0)  # 500 from rollouts in the target's instance, 500 random
    policy = OnnxPolicy(path)
    got, expected = policy.act(obs), target.act(obs)
    assert got.shape == expected.shape and got.dtype == expected.dtype
    if expected.dtype.kind == "i":  # discrete: the same actions
        np.testing.assert_array_equal(got, expected)
        assert len(np.unique(expected)) > 1  # the observations do exercise the decision
    else:
        assert np.abs(got - expected).max() <= 1e-5
        assert np.all(got >= target.policy.action_space.low) and np.all(got <= target.policy.action_space.high)
    single = policy.act(obs[0])  # one observation, as a controller loop calls it
    np.testing.assert_allclose(single, expected[0], atol=1e-5)
    assert np.shape(single) == np.shape(expected[0])


def test_graph_reads_the_raw_observation_and_normalises_it_itself(runs, tmp_path):
    """A graph that forgot a normalisation would still run; this one must differ on shifted statistics."""
    target = load_target(runs("acrobot-multipolar"))
    obs = probe_observations(target, 400, seed=1)
    shifted = dataclasses.replace(target, obs_mean=target.obs_mean + 3 * np.sqrt(target.obs_var))
    a = OnnxPolicy(export_target(target, tmp_path / "a.onnx")).act(obs)
    b = OnnxPolicy(export_target(shifted, tmp_path / "b.onnx")).act(obs)
    np.testing.assert_array_equal(b, shifted.act(obs))
    assert not np.array_equal(a, b)


def test_cli_export_writes_the_graph_with_its_metadata(runs, tmp_path):
    run = runs("cartpole-multipolar")
    out = tmp_path / "deploy" / "policy.onnx"
    proc = run_cli("export", run, "-o", str(out), check=True)
    assert proc.stdout.startswith(f"wrote {out}")
    model = onnx.load(str(out))
    onnx.checker.check_model(model, full_check=True)
    meta = {p.key: p.value for p in model.metadata_props}
    config = json.loads(Path(run, "config.json").read_text())
    assert meta["multipolar.run"] == config["name"] == os.path.basename(run)
    assert meta["multipolar.method"] == "multipolar" and meta["multipolar.env"] == "cartpole"
    assert meta["multipolar.version"] == __version__
    recorded = [{k: s[k] for k in ("id", "content_hash", "ref") if k in s} for s in config["sources"]]
    assert json.loads(meta["multipolar.sources"]) == recorded  # ids and content hashes
    assert [s["id"] for s in config["sources"]] == CASES["cartpole-multipolar"][2]
    assert "int64" in meta["multipolar.output"] and "raw observation" in meta["multipolar.input"]
    (inp,), (outp,) = model.graph.input, model.graph.output
    assert inp.name == "obs" and outp.name == "action"
    assert [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim] == ["batch", 4]
    assert [f.name for f in tmp_path.joinpath("deploy").iterdir()] == ["policy.onnx"]  # no temp file left


def test_cli_export_never_overwrites_a_file_that_is_not_an_earlier_export(runs, tmp_path):
    run = Path(runs("cartpole-multipolar"))
    policy = run / "policy.safetensors"
    before = policy.read_bytes()
    proc = run_cli("export", run, "-o", str(policy))
    assert proc.returncode == 2 and "is not an .onnx file" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert policy.read_bytes() == before  # the run still holds its policy
    out = tmp_path / "policy.onnx"
    for _ in range(2):  # an earlier export is replaced
        assert run_cli("export", run, "-o", str(out)).returncode == 0 and onnx.load(str(out)).graph.input


def test_export_of_a_run_whose_source_changed_is_refused(runs, zoo, tmp_path):
    run = runs("cartpole-multipolar")
    changed = tmp_path / "zoo"
    shutil.copytree(zoo, changed)
    family = get_family("cartpole")
    save_source(changed, random_actor(np.random.default_rng(9), hidden=(64, 64)),
                meta_for(family, {p.name: p.low for p in family.params}, resolve(family), entry_id="cartpole-i1-s1"),
                overwrite=True)
    out = tmp_path / "policy.onnx"
    with pytest.raises(UserError, match=r"^source cartpole-i1-s1 .*is not the one this (target|run) was trained with"):
        export(run, out, zoo=changed)
    assert not out.exists()
    assert export(run, out, zoo=zoo).is_file()  # the zoo it was trained with


def push_towards_the_lean(obs: np.ndarray) -> np.ndarray:
    return (obs[:, 2] > 0).astype(np.int64)


# a source written as Python code (not MLP data): nothing a graph can hold
BALANCE_RULE = Controller("balance-rule", family="cartpole", act=push_towards_the_lean, observation_shape=(4,),
                          action_space=spaces.Discrete(2))


def test_a_source_that_is_code_is_refused(runs, tmp_path):
    target = load_target(runs("cartpole-multipolar"))
    bank = SourceBank([target.bank.sources[0], BALANCE_RULE, *target.bank.sources[2:]])
    out = tmp_path / "policy.onnx"
    with pytest.raises(UserError, match=r"^source linear is a Python controller \(Controller\), not MLP data"):
        export_target(dataclasses.replace(target, bank=bank), out)
    assert not out.exists()


def test_missing_onnx_package_gives_the_install_hint(runs, tmp_path):
    blocked = tmp_path / "blocked" / "onnx"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('onnx is not installed (blocked by the test)')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocked.parent), os.environ.get("PYTHONPATH", "")]),
           "PYTHONWARNINGS": "ignore"}
    out = tmp_path / "policy.onnx"
    proc = subprocess.run([sys.executable, "-m", "multipolar_cli", "export", runs("cartpole-multipolar"), "-o",
                           str(out)], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        'error: ONNX export and inference need the onnx and onnxruntime packages: pip install "multipolar[onnx]"']
    assert not out.exists()


def test_onnx_policy_refuses_observations_of_another_size(runs, tmp_path):
    policy = OnnxPolicy(export(runs("cartpole-a2t"), tmp_path / "p.onnx"))
    with pytest.raises(ValueError, match=r"takes \(N, 4\)"):
        policy.act(np.zeros((3, 5), np.float32))
    (tmp_path / "bad.onnx").write_bytes(b"not a graph")
    with pytest.raises(UserError, match="not a loadable ONNX graph"):
        OnnxPolicy(tmp_path / "bad.onnx")


def test_a_forward_pass_that_branches_on_values_is_refused(runs, tmp_path):
    """Tracing would freeze a Python branch on tensor values at the example's values: refuse, write nothing."""
    target = load_target(runs("cartpole-a2t"))
    head = target.policy.action_net
    forward = head.forward
    head.forward = lambda latent: forward(latent) * (2.0 if float(latent[1].sum()) > 0 else 1.0)
    out = tmp_path / "policy.onnx"
    with pytest.raises(RuntimeError, match="does not trace into a fixed graph"):
        export_target(target, out)
    assert not out.exists()
