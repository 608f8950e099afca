"""`multipolar zoo import-sb3`: real SB3 models, trained here for a few hundred steps and saved as SB3
does, become zoo sources whose deterministic actions are the model's; crafted files run no code."""

from __future__ import annotations

import base64
import builtins
import copy
import hashlib
import io
import json
import pickle
import re
import warnings
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
from torch import nn

from multipolar_cli.envs import get_family, instances
from multipolar_cli.errors import UserError
from multipolar_cli.zoo.sb3 import ALLOWED_GLOBALS, SafeUnpickler, find_vecnormalize, load_sb3, read_sb3_zip, read_vecnormalize
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.zoo.store import load_source
from tests.conftest import run_cli

N_OBS = 1000


def train(tmp_path: Path, algo, family_name: str, steps: int, params: dict | None = None, vecnormalize: bool = False,
          **kwargs):
    """A real SB3 model on the family's env, saved as SB3 (and RL Zoo, for VecNormalize) save them."""
    family = get_family(family_name)
    params = params or family.default_params()
    venv = DummyVecEnv([lambda: family.make(params)])
    if vecnormalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True)
    model = algo("MlpPolicy", venv, seed=0, **copy.deepcopy(kwargs))  # SAC writes into policy_kwargs
    model.learn(steps)
    path = tmp_path / f"{algo.__name__.lower()}-{family_name}.zip"
    model.save(path)
    vn_path = None
    if vecnormalize:
        vn_path = tmp_path / "vec_normalize.pkl"
        venv.save(str(vn_path))
    return model, venv, path, vn_path


def observations(dim: int, seed: int = 0) -> np.ndarray:
    """Wide enough that normalised values reach VecNormalize's clip and the actions vary."""
    return (np.random.default_rng(seed).normal(size=(N_OBS, dim)) * 3).astype(np.float32)


def imported(tmp_path: Path, zip_path: Path, env: str, *extra: str):
    zoo = tmp_path / "zoo"
    proc = run_cli("zoo", "import-sb3", str(zip_path), "--env", env, "--zoo", str(zoo), *extra, check=True)
    (path,) = zoo.glob("*.safetensors")
    return load_source(path), proc


def assert_same_actions(entry, model, raw: np.ndarray, venv=None) -> None:
    """The source on raw observations against SB3's predict on what the model saw (normalised)."""
    seen = venv.normalize_obs(raw) if isinstance(venv, VecNormalize) else raw
    expected = model.predict(seen.astype(np.float32), deterministic=True)[0]
    got = SourceBank([entry.actor])(raw)[:, 0]
    if entry.actor.output == "argmax":
        assert len(np.unique(expected)) > 1  # a constant policy would not test the weights
        np.testing.assert_array_equal(got.argmax(1), expected)
    else:
        assert np.std(expected, axis=0).min() > 1e-3
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_ppo_discrete_on_the_stock_env(tmp_path):
    model, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 256, n_steps=64, batch_size=64, n_epochs=2)
    entry, proc = imported(tmp_path, zip_path, "cartpole", "--default-instance")
    assert_same_actions(entry, model, observations(4))
    m = entry.meta
    assert m.id == "sb3-ppo-cartpole" and m.algorithm == "ppo" and m.family == "cartpole"
    assert (m.architecture.activation, m.architecture.output, m.architecture.hidden) == ("tanh", "argmax", [64, 64])
    assert m.instance.id == -1 and m.instance.file is None
    assert m.instance.params == get_family("cartpole").default_params()
    assert m.timesteps == model.num_timesteps and m.seed == 0 and m.final_return is None
    assert m.hyperparameters["n_steps"] == 64 and m.hyperparameters["gamma"] == 0.99
    assert m.provenance["kind"] == "sb3" and m.provenance["sb3_version"]
    assert m.provenance["sha256"] == hashlib.sha256(zip_path.read_bytes()).hexdigest()
    assert not m.obs_norm.enabled and "SB3's default for PPO" in proc.stderr
    # the entry is an ordinary source: evaluate checks it against its env and runs it
    run_cli("zoo", "evaluate", m.id, "--zoo", str(tmp_path / "zoo"), "--episodes", "1", check=True)


def test_ppo_box_with_vecnormalize_and_relu_on_a_sampled_instance(tmp_path):
    inst_file = tmp_path / "ll.json"
    run_cli("sample-envs", "lunarlander", "-n", "2", "--seed", "4", "-o", str(inst_file), check=True)
    inst = instances.read(inst_file).get(1)
    model, venv, zip_path, vn_path = train(
        tmp_path, PPO, "lunarlander", 256, params=inst.params, vecnormalize=True, n_steps=64, batch_size=64,
        n_epochs=2, policy_kwargs={"activation_fn": nn.ReLU, "net_arch": [32, 32]})
    stats = tmp_path / "elsewhere" / "stats.pkl"
    stats.parent.mkdir()
    vn_path.rename(stats)
    entry, proc = imported(tmp_path, zip_path, "lunarlander", "--instance", str(inst_file), "--id", "1",
                           "--vecnormalize", str(stats), "--zoo-id", "ll-ppo")
    raw = observations(8)
    assert np.abs(venv.normalize_obs(raw)).max() == venv.clip_obs  # clipping is exercised
    assert_same_actions(entry, model, raw, venv)
    m = entry.meta
    assert m.id == "ll-ppo" and m.architecture.activation == "relu" and m.architecture.output == "clip"
    assert m.instance.id == 1 and m.instance.file == "ll.json" and m.instance.key == inst.key("lunarlander")
    assert m.obs_norm.enabled and m.obs_norm.clip == venv.clip_obs and m.obs_norm.epsilon == venv.epsilon
    np.testing.assert_array_equal(entry.actor.obs_mean, venv.obs_rms.mean)
    assert m.provenance["vecnormalize_sha256"] == hashlib.sha256(stats.read_bytes()).hexdigest()
    assert "policy_kwargs.activation_fn = ReLU" in proc.stderr
    # where RL Zoo puts it (<env>/vecnormalize.pkl beside <env>.zip), the file is found and used
    (tmp_path / zip_path.stem).mkdir()
    stats.rename(tmp_path / zip_path.stem / "vecnormalize.pkl")
    (tmp_path / "zoo" / "ll-ppo.safetensors").unlink()
    found, proc = imported(tmp_path, zip_path, "lunarlander", "--instance", str(inst_file), "--id", "1")
    assert "found beside the model" in proc.stderr
    np.testing.assert_array_equal(SourceBank([found.actor])(raw), SourceBank([entry.actor])(raw))
    # and without its statistics the same model acts differently: the file really matters
    (tmp_path / "zoo" / f"{found.meta.id}.safetensors").unlink()
    plain, proc = imported(tmp_path, zip_path, "lunarlander", "--instance", str(inst_file), "--id", "1",
                           "--no-vecnormalize")
    assert "not normalised (no VecNormalize file)" in proc.stderr
    assert not np.allclose(SourceBank([plain.actor])(raw), SourceBank([entry.actor])(raw), atol=1e-3)


OFF_POLICY = {"learning_starts": 100, "batch_size": 32, "buffer_size": 1000, "policy_kwargs": {"net_arch": [32, 32]}}


@pytest.mark.parametrize("algo,env,kwargs,output,activation", [
    (SAC, "lunarlander", OFF_POLICY, "tanh", "relu"),
    (TD3, "lunarlander", OFF_POLICY, "tanh", "relu"),
    (DQN, "cartpole", OFF_POLICY, "argmax", "relu"),
    (A2C, "cartpole", {"n_steps": 8}, "argmax", "tanh"),
], ids=["sac", "td3", "dqn", "a2c"])
def test_other_algorithms(tmp_path, algo, env, kwargs, output, activation):
    model, venv, zip_path, _ = train(tmp_path, algo, env, 200, **kwargs)
    entry, _ = imported(tmp_path, zip_path, env, "--default-instance")
    assert entry.meta.algorithm == algo.__name__.lower()
    assert entry.actor.output == output and entry.actor.activation == activation
    assert_same_actions(entry, model, observations(venv.observation_space.shape[0]))


def test_vecnormalize_reader_gives_the_statistics_of_any_pickle_protocol(tmp_path):
    family = get_family("cartpole")
    venv = VecNormalize(DummyVecEnv([lambda: family.make(family.default_params())]), clip_obs=5.0)
    venv.reset()
    for _ in range(20):
        venv.step(np.array([venv.action_space.sample()]))  # the spaces now carry sampled generators
    for protocol in (3, 4, 5):
        path = tmp_path / f"vn{protocol}.pkl"
        path.write_bytes(pickle.dumps(venv, protocol=protocol))
        stats = read_vecnormalize(path)
        np.testing.assert_array_equal(stats.mean, venv.obs_rms.mean)
        np.testing.assert_array_equal(stats.var, venv.obs_rms.var)
        assert (stats.clip_obs, stats.epsilon, stats.norm_obs) == (5.0, venv.epsilon, True)


class WritesMarker:
    """A pickle payload that creates a file when unpickled: what a hostile model file would do."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return builtins.open, (self.marker, "w")


def assert_refused(proc, *phrases: str) -> None:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for p in phrases:
        assert p in lines[0], lines[0]


def test_payload_writes_its_marker_when_unpickled_plainly(tmp_path):
    pickle.loads(pickle.dumps(WritesMarker(tmp_path / "proof")))  # so the refusals below mean something
    assert (tmp_path / "proof").exists()
    with pytest.raises(pickle.UnpicklingError, match="io.open"):  # builtins.open is io.open
        SafeUnpickler(io.BytesIO(pickle.dumps(WritesMarker(tmp_path / "m")))).load()
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("where", ["whole file", "inside a real VecNormalize"])
def test_crafted_vecnormalize_is_refused_without_running(tmp_path, where):
    _, venv, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, vecnormalize=True, n_steps=64, batch_size=64,
                                 n_epochs=1)
    marker = tmp_path / "marker"
    evil = tmp_path / "vec_normalize.pkl"
    if where == "whole file":
        evil.write_bytes(pickle.dumps(WritesMarker(marker)))
    else:
        venv.extra = WritesMarker(marker)  # pickled with the genuine statistics
        venv.save(str(evil))
    proc = run_cli("zoo", "import-sb3", str(zip_path), "--env", "cartpole", "--default-instance",
                   "--vecnormalize", str(evil), "--zoo", str(tmp_path / "zoo"))
    assert_refused(proc, "VecNormalize file vec_normalize.pkl: refused", "io.open")
    assert not marker.exists() and not (tmp_path / "zoo").exists()


def rezip(src: Path, dst: Path, replace: dict[str, bytes | None]) -> Path:
    """A copy of an SB3 zip with members replaced (or dropped, for None)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if info.filename not in replace:
                zout.writestr(info, zin.read(info.filename))
        for name, data in replace.items():
            if data is not None:
                zout.writestr(name, data)
    return dst


def test_serialized_data_is_never_decoded_and_pickled_weights_are_refused(tmp_path):
    model, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    marker = tmp_path / "marker"
    with zipfile.ZipFile(zip_path) as zf:
        data = json.loads(zf.read("data"))
    blob = base64.b64encode(pickle.dumps(WritesMarker(marker))).decode()
    data["policy_kwargs"] = {":type:": "<class 'dict'>", ":serialized:": blob}
    data["observation_space"][":serialized:"] = blob
    poisoned = rezip(zip_path, tmp_path / "poisoned.zip", {"data": json.dumps(data).encode()})
    entry, proc = imported(tmp_path, poisoned, "cartpole", "--default-instance")
    assert not marker.exists()
    assert "not readable without unpickling" in proc.stderr  # the activation is SB3's default, and said so
    assert_same_actions(entry, model, observations(4))

    buf = io.BytesIO()
    torch.save({"mlp_extractor.policy_net.0.weight": WritesMarker(marker)}, buf)
    evil = rezip(zip_path, tmp_path / "evil.zip", {"policy.pth": buf.getvalue()})
    proc = run_cli("zoo", "import-sb3", str(evil), "--env", "cartpole", "--default-instance", "--zoo", str(tmp_path),
                   env={"PYTHONWARNINGS": "default"})  # one line even with warnings shown: torch's are silenced
    assert_refused(proc, "policy.pth refused by torch's weights-only loader", "not an allowed global")
    assert "file an issue" not in proc.stderr and "allowlist" not in proc.stderr  # not torch's advice to trust it
    assert not marker.exists()


def test_malformed_and_oversized_zips_are_refused(tmp_path):
    _, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    raw = zip_path.read_bytes()
    cases = {
        "garbage.zip": (b"PK\x03\x04 not really a zip" * 10, "not a zip file"),
        "truncated.zip": (raw[:1000], "not a zip file"),
        "cut.zip": (raw[:-100], "truncated, or not a Stable-Baselines3 model"),  # the last directory is policy.pth's
        "corrupt.zip": (raw[:200] + bytes(400) + raw[600:], "not a readable zip file"),
    }
    for name, (content, phrase) in cases.items():
        (tmp_path / name).write_bytes(content)
    no_policy = rezip(zip_path, tmp_path / "no-policy.zip", {"policy.pth": None})
    many = tmp_path / "many.zip"
    with zipfile.ZipFile(many, "w") as zf:
        for i in range(300):
            zf.writestr(f"m{i}", b"")
    bomb = tmp_path / "bomb.zip"  # 300 MB of zeros in a few hundred KB
    with zipfile.ZipFile(zip_path) as zin, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zout:
        zout.writestr("data", zin.read("data"))
        with zout.open("policy.pth", "w", force_zip64=True) as f:
            chunk = bytes(1 << 20)
            for _ in range(300):
                f.write(chunk)
    assert bomb.stat().st_size < 2 << 20
    twice = tmp_path / "twice.zip"  # a second data member: zipfile reads the last, a scanner may read the first
    with zipfile.ZipFile(zip_path) as zin, zipfile.ZipFile(twice, "w") as zout, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile's "Duplicate name" warning: what is being made
        for info in zin.infolist():
            zout.writestr(info, zin.read(info.filename))
        zout.writestr("data", b"{}")
    inner = io.BytesIO()  # policy.pth (torch's own zip) with a record given twice
    with zipfile.ZipFile(zip_path) as zin:
        with zipfile.ZipFile(io.BytesIO(zin.read("policy.pth"))) as pth, zipfile.ZipFile(inner, "w") as out, \
                warnings.catch_warnings():
            warnings.simplefilter("ignore")
            records = [(info.filename, pth.read(info.filename)) for info in pth.infolist()]
            for name, raw in records + records[-1:]:  # (writestr of a ZipInfo would move its header offset)
                out.writestr(zipfile.ZipInfo(name), raw)
    twice_pth = rezip(zip_path, tmp_path / "twice-pth.zip", {"policy.pth": inner.getvalue()})
    expected = {**{tmp_path / n: p for n, (_, p) in cases.items()}, no_policy: "no policy.pth in the zip",
                many: "a zip of 300 members", bomb: "refused as a possible zip bomb",
                twice: "the zip holds 2 members named data", twice_pth: "policy.pth holds two records of one name"}
    for path, phrase in expected.items():
        if path.name in ("garbage.zip", "bomb.zip"):  # the CLI's contract once; the rest in-process
            proc = run_cli("zoo", "import-sb3", str(path), "--env", "cartpole", "--default-instance",
                           "--zoo", str(tmp_path / "zoo"))
            assert_refused(proc, phrase)
        else:
            with pytest.raises(UserError, match=re.escape(phrase)) as e:
                read_sb3_zip(path)
            assert "\n" not in str(e.value)
    assert not (tmp_path / "zoo").exists()


def test_tensors_that_are_not_stored_numbers_and_odd_action_counts_are_refused(tmp_path):
    _, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    with zipfile.ZipFile(zip_path) as zf:
        state = torch.load(io.BytesIO(zf.read("policy.pth")), weights_only=True)
        data = json.loads(zf.read("data"))

    def policy_with(name: str, tensor: torch.Tensor) -> Path:
        buf = io.BytesIO()
        torch.save({**state, name: tensor}, buf)
        return rezip(zip_path, tmp_path / f"{name}.zip", {"policy.pth": buf.getvalue()})

    # 4 stored bytes that load as 10^12 numbers (torch.save keeps a view's strides): refused before any copy
    bomb = policy_with("expanded", torch.zeros(1).expand(10**6, 10**6))
    assert bomb.stat().st_size < 1 << 20
    proc = run_cli("zoo", "import-sb3", str(bomb), "--env", "cartpole", "--default-instance", "--zoo",
                   str(tmp_path / "zoo"))
    assert_refused(proc, "parameter expanded holds 1,000,000,000,000 numbers but stores 1 (an expanded view)")
    with pytest.raises(UserError, match="is a torch.sparse_coo tensor on cpu, not a dense one"):
        read_sb3_zip(policy_with("sparse", torch.eye(3).to_sparse()))
    assert read_sb3_zip(policy_with("sliced", torch.arange(20.0)[5:10])).state["sliced"].tolist() == \
        [5.0, 6.0, 7.0, 8.0, 9.0]  # a view within what is stored is its numbers
    family = get_family("cartpole")
    for n, phrase in (("\u00b2", "is not a number of actions"), ("9" * 5000, "is not a number of actions"),
                      ("3", "chooses among 3 actions, the env has 2")):
        odd = rezip(zip_path, tmp_path / "odd-n.zip", {"data": json.dumps(
            {**data, "action_space": {**data["action_space"], "n": n}}).encode()})
        with pytest.raises(UserError, match=phrase):
            load_sb3(odd, family, family.default_params())
    assert not (tmp_path / "zoo").exists()


class ImageEnv(gym.Env):
    """Just the spaces of an Atari-like env: enough for SB3 to build (and save) a CnnPolicy."""

    observation_space = gym.spaces.Box(0, 255, (36, 36, 1), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        return np.zeros((36, 36, 1), np.uint8), {}

    def step(self, action):
        return np.zeros((36, 36, 1), np.uint8), 0.0, True, False, {}


def test_models_sources_cannot_represent_are_refused(tmp_path):
    """Untrained but genuine SB3 models: a CNN, gSDE, an ELU activation, and a model of another env."""
    ll = get_family("lunarlander")
    cp = get_family("cartpole")
    ll_env, cp_env = ll.make(ll.default_params()), cp.make(cp.default_params())
    models = {
        "cnn": (PPO("CnnPolicy", ImageEnv(), n_steps=16, batch_size=16), "cartpole", "CNN or custom feature extractor"),
        "gsde": (PPO("MlpPolicy", ll_env, use_sde=True), "lunarlander", "gSDE"),
        "elu": (SAC("MlpPolicy", ll_env, buffer_size=100, policy_kwargs={"activation_fn": nn.ELU}), "lunarlander",
                "activation ELU is not supported"),
        "other-env": (PPO("MlpPolicy", cp_env), "acrobot", "observes shape (4,), the env gives (6,)"),
        "dqn-box": (DQN("MlpPolicy", cp_env, buffer_size=100), "lunarlander", "a DQN model, but lunarlander has"),
    }
    for name, (model, env, phrase) in models.items():
        path = tmp_path / f"{name}.zip"
        model.save(path)
        if name == "cnn":
            proc = run_cli("zoo", "import-sb3", str(path), "--env", env, "--default-instance", "--zoo",
                           str(tmp_path / "z"))
            assert_refused(proc, phrase)
        else:
            family = get_family(env)
            with pytest.raises(UserError, match=re.escape(phrase)) as e:
                load_sb3(path, family, family.default_params())
            assert "\n" not in str(e.value)
    assert not (tmp_path / "z").exists()


def test_activation_override_and_argument_checks(tmp_path):
    _, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    zoo = str(tmp_path / "zoo")
    entry, proc = imported(tmp_path, zip_path, "cartpole", "--default-instance", "--activation", "relu")
    assert entry.actor.activation == "relu" and "(--activation)" in proc.stderr
    with pytest.raises(UserError, match="--activation 'elu': choose tanh or relu"):
        load_sb3(zip_path, get_family("cartpole"), get_family("cartpole").default_params(), activation="elu")
    for args, phrase in [
        ([], "give either --instance FILE --id N"),
        (["--instance", str(tmp_path / "x.json")], "--instance and --id go together"),
        (["--default-instance", "--zoo-id", "Bad Id"], "--zoo-id 'Bad Id'"),
        (["--default-instance"], "already exists"),  # the entry imported above
    ]:
        assert_refused(run_cli("zoo", "import-sb3", str(zip_path), "--env", "cartpole", "--zoo", zoo, *args), phrase)


def test_library_checks_the_vecnormalize_file(tmp_path):
    _, _, zip_path, _ = train(tmp_path, PPO, "cartpole", 64, n_steps=64, batch_size=64, n_epochs=1)
    ac = get_family("acrobot")
    other = VecNormalize(DummyVecEnv([lambda: ac.make(ac.default_params())]))
    other.save(str(tmp_path / "acrobot.pkl"))
    cp = get_family("cartpole")
    with pytest.raises(UserError, match="statistics for 6 observations, cartpole observes 4"):
        load_sb3(zip_path, cp, cp.default_params(), vecnormalize=tmp_path / "acrobot.pkl")
    # beside the model: one is used, two are ambiguous, and --no-vecnormalize ignores them
    (tmp_path / "vec_normalize.pkl").write_bytes(b"")
    assert find_vecnormalize(zip_path) == (tmp_path / "vec_normalize.pkl", True)
    assert find_vecnormalize(zip_path, ignore=True) == (None, False)
    assert find_vecnormalize(zip_path, tmp_path / "acrobot.pkl") == (tmp_path / "acrobot.pkl", False)
    (tmp_path / "vecnormalize.pkl").write_bytes(b"")
    with pytest.raises(UserError, match="several VecNormalize files beside ppo-cartpole.zip"):
        find_vecnormalize(zip_path)
    with pytest.raises(UserError, match="exclude each other"):
        find_vecnormalize(zip_path, tmp_path / "acrobot.pkl", ignore=True)


def test_a_refusal_quotes_no_more_of_the_pickle_than_a_line(tmp_path):
    """A dtype argument that is a list of 1,000 references to one 1 MiB string: its repr would be a
    gigabyte (3 GB of memory, then a traceback, before). The refusal names it in a few words."""
    big = "x" * 2**20
    binunicode = b"X" + len(big).to_bytes(4, "little") + big.encode()
    blob = b"\x80\x02cnumpy\ndtype\n]q\x00(" + binunicode + b"q\x01" + b"h\x01" * 999 + b"e\x85R."
    (tmp_path / "v.pkl").write_bytes(blob)
    long_name = b"\x80\x02c" + b"m" * 2**20 + b"\nname\n."  # a global whose module name is a MiB long
    (tmp_path / "g.pkl").write_bytes(long_name)
    for name, phrase in (("v.pkl", "numpy dtype a list is not a plain number type"), ("g.pkl", "it asks for mmm")):
        with pytest.raises(UserError, match=phrase) as e:
            read_vecnormalize(tmp_path / name)
        assert len(str(e.value)) < 300


@pytest.mark.parametrize("module,name,refusal", [
    (b"numpy", b"ndarray", "refused, it sets an attribute of _NDArray"),
    (b"numpy", b"dtype", "refused, it sets an attribute of _dtype"),
    (b"numpy._core.multiarray", b"_reconstruct", "refused, it sets an attribute of _reconstruct"),
    (b"stable_baselines3.common.vec_env.vec_normalize", b"VecNormalize", "not a readable pickle"),  # its __setstate__
])
def test_a_pickle_cannot_change_the_stand_ins_of_later_loads(tmp_path, module, name, refusal):
    """A BUILD on a global sets attributes on it (slot state with setattr; a function's __dict__): the
    stand-ins are frozen, so the next file is read by the same allow-list as the first."""
    messages = []
    for state in (b"N}X\x07\x00\x00\x00plantedK\x01s\x86b", b"}X\x07\x00\x00\x00plantedK\x01sb"):  # slots; dict
        (tmp_path / "p.pkl").write_bytes(b"\x80\x02c" + module + b"\n" + name + b"\n" + state + b".")
        with pytest.raises(UserError, match="VecNormalize file p.pkl: ") as e:
            read_vecnormalize(tmp_path / "p.pkl")
        messages.append(str(e.value))
        assert not any(hasattr(v, "planted") for v in ALLOWED_GLOBALS.values())
    assert refusal in messages[0] and all("\n" not in m for m in messages), messages
    family = get_family("cartpole")
    venv = VecNormalize(DummyVecEnv([lambda: family.make(family.default_params())]))
    venv.reset()
    (tmp_path / "real.pkl").write_bytes(pickle.dumps(venv))
    np.testing.assert_array_equal(read_vecnormalize(tmp_path / "real.pkl").mean, venv.obs_rms.mean)


def test_a_vecnormalize_number_past_floats_range_is_one_line():
    from multipolar_cli.zoo.sb3 import _number

    with pytest.raises(UserError, match=r"VecNormalize file v.pkl: clip_obs = inf is not a positive finite number"):
        _number(10**400, "clip_obs", "v.pkl")
