"""A finished run's policy.safetensors reloads into a target that acts exactly as the trained model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch as th

from multipolar_cli.training import jobs as training
from multipolar_cli.training.config import resolve
from multipolar_cli.envs import get_family
from multipolar_cli.errors import UserError
from multipolar_cli.envs.instances import Instance
from multipolar_cli.zoo.sources import SourceBank, normalize_obs
from multipolar_cli.deploy.target import Target, deterministic_action, load_target
from multipolar_cli.zoo.store import Zoo, save_source
from tests.conftest import run_cli
from tests.test_sources_zoo import meta_for, random_actor

CASES = [
    ("cartpole", "multipolar", {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 256),
    ("acrobot", "a2t", {"n_envs": 2, "n_steps": 64, "batch_size": 64}, 256),  # VecNormalize statistics
    ("lunarlander", "multipolar", {"learning_starts": 20}, 80),  # SAC
    ("cartpole", "mlp", {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 128),
    ("pendulum-swingup", "multipolar", {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 128),  # Gaussian mean
    ("lunarlander", "mlp", {"learning_starts": 20}, 60),
]


@pytest.mark.parametrize("env,method,overrides,steps", CASES)
def test_reloaded_target_acts_as_the_trained_model(tmp_path, rng, monkeypatch, env, method, overrides, steps):
    family = get_family(env)
    params = {p.name: p.low + 0.3 * (p.high - p.low) for p in family.params}
    probe = family.make(params)
    obs_dim = probe.observation_space.shape[0]
    box = hasattr(probe.action_space, "low")
    d = probe.action_space.shape[0] if box else probe.action_space.n
    output = ("tanh" if family.algorithm == "sac" else "clip") if box else "argmax"
    zoo = tmp_path / "zoo"
    cfg = resolve(family, overrides, steps)
    ids = []
    for i in range(2):
        actor = random_actor(rng, obs_dim=obs_dim, d=d, output=output, norm=env != "lunarlander")
        meta = meta_for(family, {p.name: p.low for p in family.params}, cfg, entry_id=f"src-{i}")
        meta["algorithm"] = family.algorithm
        save_source(zoo, actor, meta)
        ids.append(f"src-{i}")
    z = Zoo(zoo)
    entries = [z.load(i) for i in ids]
    job = training.make_transfer_job(family, Instance(id=5, params=params), method, 3, cfg, entries, z, tmp_path / "runs")
    captured = {}
    original = training.save_target_policy

    def capture(path, model, config):
        captured["model"] = model
        original(path, model, config)

    monkeypatch.setattr(training, "save_target_policy", capture)
    result = training.run_transfer(job, lambda *a: None)
    target = load_target(result["path"])
    model = captured["model"]
    raw = np.stack([probe.reset(seed=s)[0] for s in range(64)]).astype(np.float32)
    raw += rng.normal(scale=0.2, size=raw.shape).astype(np.float32)
    norm = training.find_vecnormalize(model.get_env())
    if method == "mlp":
        x = norm.normalize_obs(raw) if norm is not None else raw
    else:
        x = {"obs": raw, "sources": SourceBank([e.actor for e in entries])(raw)}
        x = norm.normalize_obs(x) if norm is not None else x
    expected = model.predict(x, deterministic=True)[0]
    np.testing.assert_allclose(target.act(raw), expected, atol=1e-6)
    assert np.allclose(target.act(raw[0]), expected[0], atol=1e-6)  # a single observation too

    # the CLI evaluates it in its own instance
    rows = json.loads(run_cli("evaluate", result["path"], "--episodes", "2", "--json", check=True).stdout)
    assert rows[0]["method"] == method and rows[0]["episodes"] == 2


def test_changed_source_is_refused(tmp_path, rng):
    family = get_family("cartpole")
    params = {p.name: p.low + 0.3 * (p.high - p.low) for p in family.params}
    cfg = resolve(family, {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 64)
    zoo = tmp_path / "zoo"
    save_source(zoo, random_actor(rng), meta_for(family, {p.name: p.low for p in family.params}, cfg, entry_id="s"))
    z = Zoo(zoo)
    job = training.make_transfer_job(family, Instance(id=5, params=params), "rpl", 1, cfg, [z.load("s")], z,
                                     tmp_path / "runs")
    path = training.run_transfer(job, lambda *a: None)["path"]
    save_source(zoo, random_actor(rng), meta_for(family, {p.name: p.low for p in family.params}, cfg, entry_id="s"),
                overwrite=True)
    with pytest.raises(UserError, match="not the one this run was trained with"):
        load_target(path)
    with pytest.raises(UserError, match="no policy.safetensors"):
        load_target(tmp_path)
    # a tensor in a type NumPy has no form of (bfloat16, float8) is refused by name, before hashing
    from safetensors import safe_open
    from safetensors.torch import save_file

    policy = Path(path) / "policy.safetensors"
    with safe_open(str(policy), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    name = next(iter(tensors))
    save_file({**tensors, name: tensors[name].to(th.bfloat16)}, str(policy), metadata=meta)
    with pytest.raises(UserError, match=f"{name} is a bfloat16 tensor, not float32 or float64"):
        load_target(path)


@pytest.mark.parametrize("env,method", [("cartpole", "multipolar"), ("cartpole", "multipolar-fixed-agg"),
                                        ("cartpole", "multipolar-no-aux-state"), ("cartpole", "rpl"),
                                        ("pendulum-swingup", "multipolar"), ("lunarlander", "multipolar"),
                                        ("lunarlander", "multipolar-no-aux-state")])
def test_multipolar_acting_path_matches_the_policy_forward(rng, env, method):
    """Target.act computes Eq. 2 in NumPy for MULTIPOLAR heads (PPO and SAC): the torch forward's actions."""
    family = get_family(env)
    params = {p.name: p.low + 0.3 * (p.high - p.low) for p in family.params}
    cfg = resolve(family, {"n_envs": 1, "n_steps": 32, "batch_size": 32} if family.algorithm == "ppo" else {})
    probe = family.make(params)
    obs_dim = probe.observation_space.shape[0]
    box = hasattr(probe.action_space, "low")
    d = probe.action_space.shape[0] if box else probe.action_space.n
    output = ("tanh" if family.algorithm == "sac" else "clip") if box else "argmax"
    bank = SourceBank([random_actor(rng, obs_dim=obs_dim, d=d, output=output)
                       for _ in range(1 if method == "rpl" else 5)])
    venv = training.make_venv(family, params, cfg, seed=0, bank=bank)
    policy = training.build_model(cfg, venv, seed=0, method=method).policy
    venv.close()
    head = policy.actor.mu if family.algorithm == "sac" else policy.action_net
    with th.no_grad():  # weights away from their init, so that theta_agg and F_aux both matter
        for p in policy.parameters():
            p.add_(th.from_numpy(rng.normal(scale=0.5, size=tuple(p.shape)).astype(np.float32)))
        if method == "multipolar-fixed-agg":
            head.theta_agg.mul_(2.0)  # a buffer: the NumPy view must follow it too
    policy.set_training_mode(False)
    mean, var = rng.normal(size=obs_dim), rng.uniform(0.5, 2, size=obs_dim)
    target = Target(family, {}, policy, bank, mean, var)
    assert target._head is head  # the NumPy path is the one under test
    raw = (rng.normal(size=(256, obs_dim)) * 2).astype(np.float32)
    x = normalize_obs(raw, mean, np.sqrt(var + 1e-8), 10.0)
    expected = deterministic_action(policy, {"obs": x, "sources": bank(raw)})
    if box:
        np.testing.assert_allclose(target.act(raw), expected, atol=1e-5)
        np.testing.assert_allclose(target.act(raw[3]), expected[3], atol=1e-5)
    else:
        np.testing.assert_array_equal(target.act(raw), expected)
        assert target.act(raw[3]) == expected[3]
    assert len(set(np.asarray(expected).reshape(len(raw), -1)[:, 0].tolist())) > 1  # not a constant policy
    with th.no_grad():  # weights changed in place after the target was built: it follows them
        head.theta_agg.mul_(-1.0)
    after = deterministic_action(policy, {"obs": x, "sources": bank(raw)})
    assert not np.array_equal(after, expected)
    np.testing.assert_allclose(target.act(raw), after, atol=1e-5)
