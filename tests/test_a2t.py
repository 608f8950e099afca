"""A2T with deterministic sources: attention over K sources + a base network, for every action type."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from multipolar_cli.training.config import resolve
from multipolar_cli.envs import get_family
from multipolar_cli.training.heads import PRE_TANH_LIMIT, A2THead
from multipolar_cli.training.policies import MultipolarPolicy
from multipolar_cli.zoo.sources import SourceActions, SourceBank
from multipolar_cli.training.jobs import build_model, make_venv, transfer_head
from tests.test_sources_zoo import random_actor


def latent(rng, n, h, k, d):
    """Base and attention features side by side, A_t, and the head's input ((h_base, h_att), A_t)."""
    hs = th.tensor(rng.normal(size=(n, 2 * h)), dtype=th.float32)
    a = th.tensor(rng.normal(size=(n, k, d)), dtype=th.float32)
    return hs, a, ((hs[:, :h], hs[:, h:]), a)


def test_attention_weights_are_a_distribution_over_k_plus_one(rng):
    head = A2THead(8, 5, 3)
    with th.no_grad():
        head.attention.weight.normal_()
    hs, a, x = latent(rng, 32, 8, 5, 3)
    w = head.weights(hs[:, 8:])
    assert w.shape == (32, 6)
    assert th.all(w >= 0)
    assert th.allclose(w.sum(1), th.ones(32), atol=1e-6)
    # F is the attention-weighted sum of the K source actions and the base network's output
    with th.no_grad():
        base = head.base(hs[:, :8])
        expected = (w[:, :5, None] * a).sum(1) + w[:, 5:] * base
        assert th.allclose(head(x), expected, atol=1e-6)


def test_sac_a2t_head_backpropagates_through_its_pre_squash_clip(rng):
    # the clip works in place on the mixture (its sum's backward does not read it): gradients reach both
    # networks' last layers, also where the mixture lies beyond the clip's limit
    head = A2THead(8, 5, 3, pre_tanh=True)
    hs, a, x = latent(rng, 32, 8, 5, 3)
    out = head(((x[0][0], x[0][1]), a.clamp(-1, 1) * 1.5))
    assert th.all(out.abs() <= float(np.arctanh(PRE_TANH_LIMIT)) + 1e-5)
    out.sum().backward()
    assert head.base.weight.grad.abs().sum() > 0 and head.attention.weight.grad.abs().sum() > 0


def test_initial_attention_is_uniform(rng):
    head = A2THead(16, 4, 2)
    hs, _, _ = latent(rng, 10, 16, 4, 2)
    with th.no_grad():
        assert th.allclose(head.weights(hs[:, 16:]), th.full((10, 5), 0.2), atol=0.01)


def force_attention(head: A2THead, j: int) -> None:
    with th.no_grad():
        head.attention.weight.zero_()
        head.attention.bias.fill_(-50.0)
        head.attention.bias[j] = 50.0


@pytest.mark.parametrize("j", [0, 2])
def test_forced_attention_reproduces_that_source_continuous(rng, j):
    head = A2THead(4, 3, 2)
    force_attention(head, j)
    _, a, x = latent(rng, 20, 4, 3, 2)
    with th.no_grad():
        assert th.allclose(head(x), a[:, j], atol=1e-6)
    sac = A2THead(4, 3, 2, pre_tanh=True)
    force_attention(sac, j)
    a01 = th.tanh(a)  # SAC: actions in [-1, 1]; tanh of the mean gives the source's action back
    x01 = (x[0], a01)
    with th.no_grad():  # (up to the pre-tanh limit near the bounds)
        assert th.allclose(th.tanh(sac(x01)), a01[:, j].clamp(-PRE_TANH_LIMIT, PRE_TANH_LIMIT), atol=1e-5)


def test_forced_attention_reproduces_that_source_discrete(rng):
    bank = SourceBank([random_actor(rng) for _ in range(3)])
    venv = SourceActions(make_vec_env("CartPole-v1", n_envs=16, seed=0, vec_env_cls=DummyVecEnv), bank)
    model = PPO(MultipolarPolicy, venv, seed=0, policy_kwargs=dict(net_arch=[32, 32], method="a2t"))
    force_attention(model.policy.action_net, 1)
    obs = venv.reset()
    for _ in range(30):
        act = model.predict(obs, deterministic=True)[0]
        np.testing.assert_array_equal(act, obs["sources"][:, 1].argmax(1))
        # Rajendran et al.'s mixture of distributions: the source's action with probability 1,
        # sampled as well as deterministic, and a finite entropy for PPO's loss
        t, _ = model.policy.obs_to_tensor(obs)
        dist = model.policy.get_distribution(t)
        probs = dist.distribution.probs.detach().numpy()
        chosen = obs["sources"][:, 1].astype(bool)
        assert np.all(probs[chosen] == 1.0) and np.all(probs[~chosen] < 1e-37)
        assert th.isfinite(dist.entropy()).all()
        np.testing.assert_array_equal(model.predict(obs, deterministic=False)[0], act)
        obs = venv.step(act)[0]


def test_discrete_a2t_is_a_mixture_of_distributions(rng):
    head = A2THead(8, 3, 4, discrete=True)
    with th.no_grad():
        head.attention.weight.normal_()
        head.base.weight.normal_()
    hs, _, _ = latent(rng, 16, 8, 3, 4)
    onehot = th.eye(4)[th.as_tensor(rng.integers(0, 4, size=(16, 3)))]
    x = ((hs[:, :8], hs[:, 8:]), onehot)
    with th.no_grad():
        w = head.weights(hs[:, 8:])
        expected = (w[:, :3, None] * onehot).sum(1) + w[:, 3:] * th.softmax(head.base(hs[:, :8]), -1)
        probs = th.softmax(head(x), -1)
    assert th.allclose(probs, expected, atol=1e-6)
    # the logit variant (method a2t-logits) reads the weighted sum of one-hots and base logits as logits
    logits_head = A2THead(8, 3, 4, discrete=True, mix="logits")
    logits_head.load_state_dict(head.state_dict())
    with th.no_grad():
        f = logits_head(x)
        assert th.allclose(f, (w[:, :3, None] * onehot).sum(1) + w[:, 3:] * head.base(hs[:, :8]), atol=1e-6)
        force_attention(logits_head, 0)  # its documented limit: at most e / (e + D - 1) on the source's action
        top = th.softmax(logits_head(x), -1).max(-1).values
    assert th.allclose(top, th.full((16,), np.e / (np.e + 3)), atol=1e-5)


def continuous_sources(rng, family, k):
    env = family.make({p.name: (p.low + p.high) / 2 for p in family.params})
    obs_dim, d = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    out = "tanh" if family.algorithm == "sac" else "clip"
    return [random_actor(rng, obs_dim=obs_dim, d=d, output=out, norm=False) for _ in range(k)]


@pytest.mark.parametrize("family_name", ["pendulum-swingup", "lunarlander"])  # PPO Gaussian, SAC actor
def test_forced_attention_reproduces_that_source_through_the_policy(rng, family_name):
    family = get_family(family_name)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    cfg = resolve(family, {"n_envs": 2} if family.algorithm == "ppo" else {}, 64)
    venv = make_venv(family, params, cfg, seed=0, bank=SourceBank(continuous_sources(rng, family, 3)))
    model = build_model(cfg, venv, seed=0, method="a2t")
    force_attention(transfer_head(model), 2)
    obs = venv.reset()
    near_bounds = 0
    for _ in range(30):
        act = model.predict(obs, deterministic=True)[0]
        src = obs["sources"][:, 2]
        if family.algorithm == "sac":  # the pre-squash mean is atanh of the action, within its limit
            near_bounds += int(np.sum(np.abs(src) > PRE_TANH_LIMIT))
            src = np.clip(src, -PRE_TANH_LIMIT, PRE_TANH_LIMIT)
        np.testing.assert_allclose(act, src, atol=1e-5)
        obs = venv.step(act)[0]
    venv.close()
    if family.algorithm == "sac":
        assert near_bounds < 0.5 * 30 * src.size  # most actions were compared exactly, not just clipped


def test_a2t_has_two_networks_of_the_baseline_architecture(rng):
    bank = SourceBank([random_actor(rng) for _ in range(4)])
    venv = SourceActions(make_vec_env("CartPole-v1", n_envs=2, seed=0, vec_env_cls=DummyVecEnv), bank)
    model = PPO(MultipolarPolicy, venv, seed=0, policy_kwargs=dict(net_arch=[64, 64], method="a2t"))
    nets = model.policy.mlp_extractor.policy_net.nets
    assert len(nets) == 2
    for net in nets:
        assert [m.out_features for m in net if isinstance(m, th.nn.Linear)] == [64, 64]
    head = model.policy.action_net
    assert head.base.out_features == 2 and head.attention.out_features == 5


@pytest.mark.parametrize("family_name,overrides,steps", [
    ("cartpole", {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 256),
    ("lunarlander", {"learning_starts": 20}, 80),
    ("pendulum-swingup", {"n_envs": 2, "n_steps": 32, "batch_size": 64}, 128),
])
def test_a2t_trains_end_to_end(rng, family_name, overrides, steps):
    family = get_family(family_name)
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    env = family.make(params)
    if hasattr(env.action_space, "n"):
        actors = [random_actor(rng, obs_dim=env.observation_space.shape[0], d=env.action_space.n) for _ in range(2)]
    else:
        actors = continuous_sources(rng, family, 2)
    env.close()
    cfg = resolve(family, overrides, steps)
    model = build_model(cfg, make_venv(family, params, cfg, seed=0, bank=SourceBank(actors)), seed=0, method="a2t")
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(steps)
    after = model.policy.state_dict()
    changed = [k for k in before if "attention" in k and not th.equal(before[k], after[k])]
    assert changed, "the attention network did not learn"
