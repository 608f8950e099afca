"""Zoo round trip, per-source normalisation, batched bank, and files that must be refused."""

from __future__ import annotations

import json
import struct
import tempfile

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from multipolar_cli.training.config import resolve
from multipolar_cli.envs import get_family
from multipolar_cli.errors import UserError
from multipolar_cli.zoo.sources import SourceActions, SourceActor, SourceBank
from multipolar_cli.training.jobs import build_model, deterministic_actor, find_vecnormalize, make_venv
from multipolar_cli.zoo.store import Zoo, content_hash, load_source, save_source


def random_actor(rng, obs_dim=4, d=2, hidden=(8, 8), output="argmax", norm=True, act="tanh"):
    sizes = [obs_dim, *hidden, d]
    w = [rng.normal(size=(sizes[i + 1], sizes[i])).astype(np.float32) for i in range(len(sizes) - 1)]
    b = [rng.normal(size=(sizes[i + 1],)).astype(np.float32) for i in range(len(sizes) - 1)]
    kw = {}
    if output != "argmax":
        kw = {"action_low": -np.ones(d, np.float32), "action_high": np.ones(d, np.float32)}
    if norm:
        kw.update(obs_mean=rng.normal(size=obs_dim) * 3, obs_var=rng.uniform(0.1, 5, size=obs_dim))
    return SourceActor(w, b, act, output, **kw)


def numpy_reference(actor: SourceActor, obs: np.ndarray) -> np.ndarray:
    """Straightforward per-source evaluation, written independently of the bank."""
    x = obs.astype(np.float64)
    if actor.obs_mean is not None:
        x = np.clip((x - actor.obs_mean) / np.sqrt(actor.obs_var + actor.obs_epsilon), -actor.obs_clip, actor.obs_clip)
    h = x.astype(np.float32)
    f = np.tanh if actor.activation == "tanh" else (lambda z: np.maximum(z, 0))
    for l, (w, b) in enumerate(zip(actor.weights, actor.biases)):
        h = h @ w.T + b
        if l < len(actor.weights) - 1:
            h = f(h)
    if actor.output == "argmax":
        return np.eye(actor.action_dim, dtype=np.float32)[h.argmax(1)]
    if actor.output == "clip":
        return np.clip(h, actor.action_low, actor.action_high)
    return actor.action_low + 0.5 * (np.tanh(h) + 1) * (actor.action_high - actor.action_low)


@pytest.mark.parametrize("output", ["argmax", "clip", "tanh"])
def test_bank_matches_each_source_alone_with_its_own_statistics(rng, output):
    # mixed architectures and activations: several stacked groups, order preserved
    actors = [random_actor(rng, output=output, hidden=(8, 8)) for _ in range(3)]
    actors += [random_actor(rng, output=output, hidden=(16,), act="relu"), random_actor(rng, output=output, norm=False)]
    bank = SourceBank(actors)
    obs = rng.normal(size=(64, 4)) * 4
    a = bank(obs)
    assert a.shape == (64, 5, 2) and a.dtype == np.float32
    for k, actor in enumerate(actors):
        np.testing.assert_allclose(a[:, k], numpy_reference(actor, obs), atol=1e-5)


@pytest.mark.parametrize("output", ["argmax", "clip", "tanh"])
@pytest.mark.parametrize("norm,hidden", [(True, (8, 8)), (False, (8, 8)), (False, ())])
def test_bank_gives_the_same_actions_at_every_batch_size_with_tiled_or_broadcast_biases(rng, monkeypatch, output,
                                                                                      norm, hidden):
    import multipolar_cli.zoo.sources as sources

    actors = [random_actor(rng, output=output, hidden=hidden, norm=norm) for _ in range(6)]
    obs = rng.normal(size=(40, 4)) * 4
    tiled = SourceBank(actors)
    sizes = (0, 1, 9, 40, 9)  # (9 twice: from its cached tiles)
    a = [tiled(obs[:n]) for n in sizes]
    assert {9, 40} <= set(tiled._single._tiles)
    monkeypatch.setattr(sources, "TILED_FLOATS", 0)  # past the budget: the broadcast biases, the same sums
    broadcast = SourceBank(actors)
    for n, a_n in zip(sizes, a):
        assert a_n.shape == (n, 6, 2)
        np.testing.assert_array_equal(a_n, broadcast(obs[:n]))  # bitwise
        if n:
            np.testing.assert_allclose(a_n, np.stack([numpy_reference(s, obs[:n]) for s in actors], 1), atol=1e-5)
    assert not {9, 40} & set(broadcast._single._tiles)
    with pytest.raises(ValueError):  # the tiles are copies: a bias cannot change under them
        tiled._single.biases[-1] += 1


def test_squashed_sources_rescale_as_sb3s_unscale_action_bit_for_bit(rng):
    """The bank rescales tanh in place, (t + 1) * (0.5 (high - low)) + low: the same numbers as SB3's
    low + 0.5 (t + 1) (high - low), over bounds of very different widths."""
    for _ in range(40):
        d = int(rng.integers(1, 5))
        low = (rng.normal(size=d) * 10 ** rng.uniform(-3, 3, size=d)).astype(np.float32)
        high = (low + np.abs(rng.normal(size=d)) * 10 ** rng.uniform(-3, 3, size=d)).astype(np.float32)
        actors = [SourceActor([rng.normal(size=(d, 4)).astype(np.float32) * 3], [rng.normal(size=d).astype(np.float32)],
                              "relu", "tanh", action_low=low, action_high=high) for _ in range(3)]
        obs = rng.normal(size=(int(rng.integers(1, 12)), 4)).astype(np.float32) * 3
        wide = np.full(d, 1e30, np.float32)  # the same sources unsquashed: the bank's own pre-squash sums
        pre = SourceBank([SourceActor(s.weights, s.biases, "relu", "clip", action_low=-wide, action_high=wide)
                          for s in actors])(obs)
        t = np.tanh(pre)
        np.testing.assert_array_equal(SourceBank(actors)(obs), low + 0.5 * (t + 1.0) * (high - low))


@pytest.mark.parametrize("change,message", [
    (lambda a: a.weights.__setitem__(0, a.weights[0].astype(np.float64) * 1e300), "finite in float32"),
    (lambda a: a.biases.__setitem__(0, a.biases[0] > 0), "floating-point arrays"),
    (lambda a: a.weights.__setitem__(1, np.ones(a.weights[1].shape, np.int64)), "floating-point arrays"),
    (lambda a: setattr(a, "obs_clip", 1e308), "obs_clip must be finite in float32"),
])
def test_sources_the_float32_bank_could_not_compute_are_refused(rng, change, message):
    """The bank computes in float32: a float64 weight of 1e300, or inputs clipped at 1e308, would act as
    inf there; bool and integer arrays are not weights."""
    actor = random_actor(rng)
    change(actor)
    with pytest.raises(ValueError, match=message):
        actor.__post_init__()
    float16 = random_actor(rng)  # a float type float32 holds exactly is fine
    float16.weights[0] = float16.weights[0].astype(np.float16)
    float16.__post_init__()


def test_each_source_uses_its_own_normalisation(rng):
    s1 = random_actor(rng)
    s2 = SourceActor(s1.weights, s1.biases, s1.activation, s1.output, obs_mean=s1.obs_mean + 5.0, obs_var=s1.obs_var * 9)
    obs = rng.normal(size=(256, 4)) * 3
    a = SourceBank([s1, s2])(obs)
    # same weights, different statistics -> different actions, each equal to its own reference
    assert not np.array_equal(a[:, 0], a[:, 1])
    np.testing.assert_array_equal(a[:, 0], numpy_reference(s1, obs))
    np.testing.assert_array_equal(a[:, 1], numpy_reference(s2, obs))


def trained(family_name, steps=2048, **overrides):
    family = get_family(family_name)
    cfg = resolve(family, overrides, steps)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    venv = make_venv(family, params, cfg, seed=0)
    model = build_model(cfg, venv, seed=0)
    model.learn(steps)
    return family, cfg, params, model


def test_training_leaves_no_log_folder_behind(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    trained("cartpole", steps=64)
    assert list(tmp_path.glob("SB3-*")) == []


def meta_for(family, params, cfg, entry_id="t-src", **kw):
    from multipolar_cli.zoo.store import env_spaces

    obs_spec, act_spec = env_spaces(family, params)
    return {"id": entry_id, "family": family.name, "env_id": family.env_id,
            "instance": {"id": 0, "params": params, "key": "k"}, "algorithm": "ppo",
            "hyperparameters": cfg.model_dump(mode="json"), "seed": 0, "timesteps": cfg.timesteps,
            "final_return": 1.0, "n_train_episodes": 1, "observation_space": obs_spec.model_dump(),
            "action_space": act_spec.model_dump(), **kw}


@pytest.mark.parametrize("family_name,overrides", [
    ("cartpole", {}),
    ("acrobot", {"n_envs": 4, "n_steps": 128, "batch_size": 128}),  # VecNormalize obs statistics
])
def test_zoo_round_trip_gives_the_trained_deterministic_actions(tmp_path, rng, family_name, overrides):
    family, cfg, params, model = trained(family_name, **overrides)
    actor = deterministic_actor(model, cfg)
    path = save_source(tmp_path, actor, meta_for(family, params, cfg))
    entry = load_source(path)
    assert entry.meta.obs_norm.enabled == cfg.normalize_obs
    raw = rng.normal(size=(3000, actor.obs_dim)) * 2
    norm = find_vecnormalize(model.get_env())
    x = norm.normalize_obs(raw) if norm is not None else raw
    expected = model.predict(x.astype(np.float32), deterministic=True)[0]
    got = SourceBank([entry.actor])(raw)[:, 0].argmax(1)
    np.testing.assert_array_equal(got, expected)
    # and the same holds inside a bank of several sources
    got4 = SourceBank([entry.actor, random_actor(rng, obs_dim=actor.obs_dim, d=actor.action_dim)] * 2)(raw)
    np.testing.assert_array_equal(got4[:, 2].argmax(1), expected)


def test_zoo_file_is_plain_safetensors(tmp_path, rng):
    family = get_family("cartpole")
    cfg = resolve(family, {}, 1000)
    params = {p.name: p.low for p in family.params}
    path = save_source(tmp_path, random_actor(rng), meta_for(family, params, cfg))
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])  # a JSON header, then raw little-endian arrays
    assert set(header) - {"__metadata__"} == {"layers.0.weight", "layers.0.bias", "layers.1.weight",
                                              "layers.1.bias", "layers.2.weight", "layers.2.bias",
                                              "obs_norm.mean", "obs_norm.var"}
    meta = json.loads(header["__metadata__"]["multipolar"])
    assert meta["content_hash"].startswith("sha256:") and meta["tool_version"] and meta["created"]
    assert b"\x80\x04" not in raw[8 : 8 + n]  # no pickle protocol marker in the header
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left nothing behind


def _valid_entry(tmp_path, rng, entry_id="t-src"):
    family = get_family("cartpole")
    cfg = resolve(family, {}, 1000)
    params = {p.name: p.low for p in family.params}
    return save_source(tmp_path, random_actor(rng), meta_for(family, params, cfg, entry_id=entry_id))


def test_truncated_file_is_refused(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    path.write_bytes(path.read_bytes()[:-17])
    with pytest.raises(UserError, match="not a readable safetensors file"):
        load_source(path)


def test_garbage_file_is_refused(tmp_path):
    path = tmp_path / "junk.safetensors"
    path.write_bytes(b"\x80\x04\x95 this is a pickle, not a zoo entry")
    with pytest.raises(UserError, match="not a readable safetensors file"):
        load_source(path)


def rewrite(path, mutate_meta=None, mutate_tensors=None, keep_hash=True):
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(path), "np") as f:
        meta = json.loads(f.metadata()["multipolar"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if mutate_meta:
        mutate_meta(meta)
    if mutate_tensors:
        mutate_tensors(tensors)
    if not keep_hash:
        from multipolar_cli.zoo.store import SourceMeta

        meta["content_hash"] = content_hash(tensors, SourceMeta.model_validate(meta))
    save_file(tensors, str(path), metadata={"multipolar": json.dumps(meta)})


def test_metadata_failing_validation_is_refused(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_meta=lambda m: m.update(algorithm="bogus"))
    with pytest.raises(UserError, match="metadata fails validation"):
        load_source(path)
    rewrite(path, mutate_meta=lambda m: m.update(algorithm="ppo", surprise=1))
    with pytest.raises(UserError, match="metadata fails validation"):
        load_source(path)
    # shown in tables, histograms and model cards: a finite 1.7e308 or markdown in an env id is refused
    for change, field in (({"final_return": 1.7e308}, "final_return"), ({"env_id": "x|<b>y</b>"}, "env_id")):
        rewrite(path, mutate_meta=lambda m, c=change: m.update(c, surprise=None) or m.pop("surprise"))
        with pytest.raises(UserError, match=f"metadata fails validation: {field}"):
            load_source(path)


def test_tampered_weights_fail_the_content_hash(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_tensors=lambda t: t["layers.0.bias"].__setitem__(0, 42.0))
    with pytest.raises(UserError, match="hash mismatch"):
        load_source(path)


@pytest.mark.parametrize("mutate", [
    lambda m: m["architecture"].update(activation="relu"),
    lambda m: m["obs_norm"].update(clip=3.0),
])
def test_behaviour_metadata_is_covered_by_the_hash(tmp_path, rng, mutate):
    """Same tensors, but metadata that changes the actions: the file no longer matches its hash."""
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_meta=mutate)
    with pytest.raises(UserError, match="hash mismatch"):
        load_source(path)


def test_tensors_must_match_the_declared_architecture(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_tensors=lambda t: t.update({"layers.0.weight": t["layers.0.weight"][:, :3].copy()}),
            keep_hash=False)
    with pytest.raises(UserError, match="zoo entry t-src"):
        load_source(path)


def test_metadata_is_bounded_before_it_is_parsed_or_trusted(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_meta=lambda m: m["architecture"].update(hidden=[1] * 400_000), keep_hash=False)
    with pytest.raises(UserError, match="its metadata has 1,2.*characters, more than the 1,048,576"):
        load_source(path)
    rewrite(path, mutate_meta=lambda m: m["architecture"].update(hidden=[8] * 5000), keep_hash=False)
    with pytest.raises(UserError, match="its metadata lists 5001 layers, its file holds 8 tensors"):
        load_source(path)


def test_an_instance_without_its_parameters_is_one_line(tmp_path, rng):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_meta=lambda m: m["instance"].update(params={}), keep_hash=False)
    from tests.conftest import run_cli

    proc = run_cli("zoo", "evaluate", str(path), "--episodes", "1")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "the own instance of source t-src: cartpole parameters must be exactly" in proc.stderr


def test_zoo_lookup(tmp_path, rng):
    _valid_entry(tmp_path, rng, "a-1")
    _valid_entry(tmp_path, rng, "b-2")
    zoo = Zoo(tmp_path)
    assert zoo.ids() == ["a-1", "b-2"]
    assert [m.id for m in zoo.list("cartpole")] == ["a-1", "b-2"] and zoo.list("acrobot") == []
    with pytest.raises(UserError, match="not found"):
        zoo.load("nope")
    with pytest.raises(UserError, match="invalid zoo id"):
        zoo.load("../etc/passwd")
    with pytest.raises(UserError, match="already exists"):
        _valid_entry(tmp_path, rng, "a-1")


def test_source_actions_are_computed_once_per_env_step_not_per_epoch(rng):
    """The rollout keeps A_t: PPO's epochs never query the sources again."""
    family = get_family("cartpole")
    params = {p.name: (p.low + p.high) / 2 for p in family.params}

    class CountingBank(SourceBank):
        rows = 0

        def __call__(self, obs):
            CountingBank.rows += np.asarray(obs).reshape(-1, 4).shape[0]
            return super().__call__(obs)

    from multipolar_cli.training.callbacks import EpisodeLog

    bank = CountingBank([random_actor(rng) for _ in range(4)])
    venv = make_vec_env(lambda: family.make(params), n_envs=4, seed=0, vec_env_cls=DummyVecEnv)
    cfg = resolve(family, {"n_envs": 4, "n_steps": 32, "batch_size": 64, "n_epochs": 10}, 256)
    model = build_model(cfg, SourceActions(venv, bank), seed=0, method="multipolar")
    episodes = EpisodeLog()
    model.learn(256, callback=episodes)
    # exactly: the reset (4 rows), 64 vec steps x 4 envs, one row per terminal observation;
    # 2 rollouts x 10 epochs of updates add nothing
    assert CountingBank.rows == 4 + 256 + len(episodes.rows)


def test_source_actions_wrapper_augments_terminal_observations(rng):
    family = get_family("cartpole")
    params = {p.name: p.low for p in family.params}
    bank = SourceBank([random_actor(rng) for _ in range(3)])
    venv = SourceActions(make_vec_env(lambda: family.make(params), n_envs=2, seed=0, vec_env_cls=DummyVecEnv), bank)
    obs = venv.reset()
    assert obs["obs"].shape == (2, 4) and obs["sources"].shape == (2, 3, 2)
    np.testing.assert_array_equal(obs["sources"], bank(obs["obs"]))
    for _ in range(500):
        obs, _, dones, infos = venv.step(np.zeros(2, dtype=int))
        if dones.any():
            i = int(np.flatnonzero(dones)[0])
            term = infos[i]["terminal_observation"]
            np.testing.assert_array_equal(term["sources"], bank(term["obs"][None])[0])
            return
    pytest.fail("no episode ended")


def test_handmade_linear_controller_is_a_zoo_source(tmp_path):
    """A controller with no hidden layer (a linear rule) saves, reloads and acts like its rule."""
    gains = np.array([0.05, 0.1, 1.0, 0.5], dtype=np.float32)
    ctrl = SourceActor([np.stack([-gains, gains])], [np.zeros(2, np.float32)], "tanh", "argmax")
    family = get_family("cartpole")
    cfg = resolve(family, {}, 1000)
    params = {p.name: p.low for p in family.params}
    meta = meta_for(family, params, cfg, entry_id="pd")
    meta.update(algorithm="handmade", timesteps=0, hyperparameters={"gains": gains.tolist()})
    entry = load_source(save_source(tmp_path, ctrl, meta))
    assert entry.meta.architecture.hidden == [] and entry.meta.algorithm == "handmade"
    obs = np.random.default_rng(1).normal(size=(500, 4))
    np.testing.assert_array_equal(SourceBank([entry.actor])(obs)[:, 0].argmax(1), (obs @ gains > 0).astype(int))


@pytest.mark.parametrize("mutate,fragment", [
    (lambda t: t.update({"obs_norm.var": t["obs_norm.var"][:1].copy()}), "statistics of shapes"),
    (lambda t: t["obs_norm.var"].__setitem__(0, -1.0), "negative observation variance"),
    (lambda t: t["layers.1.weight"].__setitem__((0, 0), np.nan), "finite"),
])
def test_inconsistent_source_arrays_are_refused(tmp_path, rng, mutate, fragment):
    path = _valid_entry(tmp_path, rng)
    rewrite(path, mutate_tensors=mutate, keep_hash=False)
    with pytest.raises(UserError, match=fragment):
        load_source(path)


def test_policy_refuses_sources_of_another_action_size(rng):
    from stable_baselines3 import PPO

    from multipolar_cli.training.policies import MultipolarPolicy

    bank = SourceBank([random_actor(rng, d=3) for _ in range(2)])  # 3 actions for CartPole's 2
    venv = SourceActions(make_vec_env("CartPole-v1", n_envs=1, seed=0, vec_env_cls=DummyVecEnv), bank)
    with pytest.raises(ValueError, match="sources give 3 actions, the env takes 2"):
        PPO(MultipolarPolicy, venv)


def test_every_shipped_zoo_entry_passes_the_full_check():
    """The shipped zoo: each file loads (hash, metadata, architecture) and has its instance file."""
    from multipolar_cli.envs.instances import read
    from multipolar_cli.zoo.store import shipped_zoo

    zoo = Zoo(shipped_zoo())
    ids = zoo.ids()
    families = {}
    for entry_id in ids:
        entry = zoo.load(entry_id)
        families.setdefault(entry.meta.family, []).append(entry)
    assert {"cartpole", "acrobot", "lunarlander", "hopper", "ant", "pendulum-swingup"} <= set(families)
    for family, entries in families.items():
        instances = read(shipped_zoo() / "instances" / f"{family}.json")
        for e in entries:
            assert instances.get(e.meta.instance.id).params == pytest.approx(e.meta.instance.params)


@pytest.mark.parametrize("output", ["argmax", "clip"])
def test_large_tanh_layers_match_each_source_and_barely_the_batch(rng, output, monkeypatch):
    """From SIGMOID_TANH_SIZE hidden values per layer, tanh goes through torch's sigmoid (on a machine
    whose NumPy tanh is scalar; here forced): each source still acts as alone, and as in a small batch
    (one-hot: the same action; continuous: to 1e-6)."""
    from multipolar_cli.zoo import sources

    monkeypatch.setattr(sources, "SIGMOID_TANH_SIZE", 8192)
    k, hidden = 64, (64, 64)
    for norm in (False, True):
        actors = [random_actor(rng, output=output, hidden=hidden, norm=norm) for _ in range(k)]
        for a in actors:  # weights of the zoo's scale, so the hidden units are not all saturated
            a.weights[:] = [w / np.sqrt(w.shape[1]) for w in a.weights]
        bank = SourceBank(actors)
        obs = rng.normal(size=(9, 4)) * 2
        assert len(obs) * k * hidden[0] >= sources.SIGMOID_TANH_SIZE > k * hidden[0]
        a = bank(obs)
        for i, actor in enumerate(actors):
            ref = numpy_reference(actor, obs)
            if output == "argmax":
                assert (a[:, i] == ref).mean() > 0.99  # only near-ties may flip
            else:
                np.testing.assert_allclose(a[:, i], ref, atol=1e-6)
        single = np.concatenate([bank(obs[j:j + 1]) for j in range(len(obs))])  # np.tanh, one row at a time
        if output == "argmax":
            assert (single == a).mean() > 0.99
        else:
            np.testing.assert_allclose(single, a, atol=1e-6)
