"""Continuous actions: SAC's pre-tanh MULTIPOLAR head, the zero-residual property, continuous zoo round trips."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from multipolar_cli.training.config import resolve
from multipolar_cli.envs import get_family
from multipolar_cli.training.heads import PRE_TANH_LIMIT, MultipolarHead, to_pre_tanh_
from multipolar_cli.zoo.sources import SourceBank
from multipolar_cli.training.jobs import (
    build_model,
    deterministic_actor,
    find_vecnormalize,
    make_venv,
)
from multipolar_cli.zoo.store import load_source, save_source
from tests.test_sources_zoo import meta_for, random_actor, trained


def test_pre_tanh_head_by_hand():
    head = MultipolarHead(1, 2, 2, pre_tanh=True)
    with th.no_grad():
        head.theta_agg.copy_(th.tensor([[1.0, 2.0], [3.0, 1.0]]))
        head.aux.weight.copy_(th.tensor([[0.5], [0.0]]))
        head.aux.bias.zero_()
    a = th.tensor([[[0.2, -0.4], [0.1, 0.6]]])  # already in [-1, 1]
    x = ((th.tensor([[2.0]]),), a)
    # F_agg = mean([[0.2, -0.8], [0.3, 0.6]]) = [0.25, -0.1]; F = atanh(F_agg) + [1.0, 0]
    expected = th.atanh(th.tensor([[0.25, -0.1]])) + th.tensor([[1.0, 0.0]])
    assert th.allclose(head(x), expected, atol=1e-6)
    # aggregates near or beyond the bounds are clipped before atanh: F stays moderate (SAC still
    # explores there), and theta_agg keeps a gradient through the clip
    with th.no_grad():
        head.theta_agg.fill_(50.0)
    out = head(x)
    assert float(out[0, 0]) == pytest.approx(float(np.arctanh(PRE_TANH_LIMIT)) + 1.0, rel=1e-5)
    assert float(np.arctanh(PRE_TANH_LIMIT)) < 2.5
    out.sum().backward()
    assert th.all(head.theta_agg.grad != 0)


def lander_setup(rng, k=3):
    family = get_family("lunarlander")
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    actors = [random_actor(rng, obs_dim=8, d=2, output="tanh", norm=False) for _ in range(k)]
    return family, params, SourceBank(actors)


def test_untrained_sac_target_acts_as_the_mean_of_its_sources(rng):
    family, params, bank = lander_setup(rng)
    cfg = resolve(family, {"learning_starts": 10}, 100)
    venv = make_venv(family, params, cfg, seed=0, bank=bank)
    model = build_model(cfg, venv, seed=0, method="multipolar")
    with th.no_grad():
        model.policy.actor.mu.aux.weight.zero_()  # F_aux exactly 0
    obs = venv.reset()
    action = model.predict(obs, deterministic=True)[0]
    mean = obs["sources"].mean(axis=1)
    np.testing.assert_allclose(action, np.clip(mean, -PRE_TANH_LIMIT, PRE_TANH_LIMIT), atol=1e-5)
    # and at the start SAC's mean is moderate even for sources at their bounds
    with th.no_grad():
        m, _, _ = model.policy.actor.get_action_dist_params(model.policy.obs_to_tensor(obs)[0])
    assert float(m.abs().max()) <= np.arctanh(PRE_TANH_LIMIT) + 1e-4


def test_sac_actor_mean_is_atanh_of_rescaled_aggregate_plus_residual(rng):
    family, params, bank = lander_setup(rng, k=2)
    cfg = resolve(family, {"learning_starts": 50}, 200)
    venv = make_venv(family, params, cfg, seed=0, bank=bank)
    model = build_model(cfg, venv, seed=0, method="multipolar")
    model.learn(200)
    actor = model.policy.actor
    obs = venv.reset()
    t = model.policy.obs_to_tensor(obs)[0]
    with th.no_grad():
        mean, log_std, _ = actor.get_action_dist_params(t)
        (h,) = actor.latent_pi(t["obs"])
        f_agg = (actor.mu.theta_agg * t["sources"]).mean(1)  # LunarLander's bounds are [-1, 1]
        expected = th.atanh(f_agg.clamp(-PRE_TANH_LIMIT, PRE_TANH_LIMIT)) + actor.mu.aux(h)
    assert th.allclose(mean, expected, atol=1e-5)
    assert not th.equal(actor.mu.theta_agg, th.ones(2, 2))  # trained
    # critics see s_t only
    q = model.policy.critic
    flipped = {"obs": t["obs"], "sources": -t["sources"]}
    act = th.zeros(1, 2)
    with th.no_grad():
        assert all(th.equal(a, b) for a, b in zip(q(t, act), q(flipped, act)))


def test_sac_replay_keeps_source_actions_of_next_states(rng):
    family, params, bank = lander_setup(rng)
    cfg = resolve(family, {"learning_starts": 10}, 120)
    model = build_model(cfg, make_venv(family, params, cfg, seed=0, bank=bank), seed=0, method="multipolar")
    model.learn(120)
    buf = model.replay_buffer
    n = buf.pos
    nxt = buf.next_observations
    np.testing.assert_allclose(nxt["sources"][:n, 0], bank(nxt["obs"][:n, 0]), atol=1e-6)


@pytest.mark.parametrize("method", ["rpl", "multipolar-fixed-agg", "multipolar-no-aux-state"])
def test_sac_variants_train(rng, method):
    family, params, bank = lander_setup(rng, k=1 if method == "rpl" else 3)
    cfg = resolve(family, {"learning_starts": 10}, 60)
    model = build_model(cfg, make_venv(family, params, cfg, seed=0, bank=bank), seed=0, method=method)
    model.learn(60)
    head = model.policy.actor.mu
    assert ("theta_agg" in dict(head.named_parameters())) == (method != "multipolar-fixed-agg")
    assert head.state_aux == (method != "multipolar-no-aux-state")


def test_sac_zoo_round_trip(tmp_path, rng):
    family = get_family("lunarlander")
    params = {p.name: (p.low + p.high) / 2 for p in family.params}
    cfg = resolve(family, {"learning_starts": 50}, 300)
    model = build_model(cfg, make_venv(family, params, cfg, seed=0), seed=0)
    model.learn(300)
    meta = meta_for(family, params, cfg, entry_id="lander")
    meta["algorithm"] = "sac"
    entry = load_source(save_source(tmp_path, deterministic_actor(model, cfg), meta))
    assert entry.meta.architecture.output == "tanh" and entry.meta.architecture.activation == "relu"
    raw = rng.normal(size=(1000, 8)).astype(np.float32)
    np.testing.assert_allclose(SourceBank([entry.actor])(raw)[:, 0], model.predict(raw, deterministic=True)[0],
                               atol=1e-5)


def test_continuous_ppo_round_trip_with_own_normalisation(tmp_path, rng):
    """A Hopper source (PPO, VecNormalize) gives the trained policy's deterministic actions."""
    family, cfg, params, model = trained("hopper", steps=256, n_envs=2, n_steps=128, batch_size=64)
    actor = deterministic_actor(model, cfg)
    assert actor.output == "clip" and actor.obs_mean is not None
    entry = load_source(save_source(tmp_path, actor, meta_for(family, params, cfg, entry_id="hop")))
    assert entry.meta.obs_norm.enabled
    raw = rng.normal(size=(1000, actor.obs_dim)) * 3
    norm = find_vecnormalize(model.get_env())
    expected = model.predict(norm.normalize_obs(raw).astype(np.float32), deterministic=True)[0]
    got = SourceBank([entry.actor])(raw)[:, 0]
    np.testing.assert_allclose(got, expected, atol=1e-5)
    assert np.all(np.abs(got) <= 1.0)  # clipped to the action bounds


@pytest.mark.parametrize("low,high", [(-1.0, 1.0), (-2.0, 2.0), (0.0, 3.0)])
def test_sac_actor_rescales_source_actions_from_the_bounds_or_not_at_all(rng, low, high):
    """A_t is moved from the env's bounds to [-1, 1] before Eq. 2; bounds of [-1, 1] skip that op."""
    from gymnasium import spaces

    from multipolar_cli.training.policies import MultipolarSACPolicy

    k, d = 3, 2
    act = spaces.Box(low, high, (d,), np.float32)
    obs_space = spaces.Dict({"obs": spaces.Box(-np.inf, np.inf, (4,), np.float32),
                             "sources": spaces.Box(low, high, (k, d), np.float32)})
    actor = MultipolarSACPolicy(obs_space, act, lambda _: 1e-3, net_arch=[8]).actor
    assert actor.rescale == ((low, high) != (-1.0, 1.0))
    with th.no_grad():
        actor.mu.theta_agg.copy_(th.tensor(rng.uniform(0.5, 1.5, size=(k, d)), dtype=th.float32))
    o = {"obs": th.tensor(rng.normal(size=(5, 4)), dtype=th.float32),
         "sources": th.tensor(rng.uniform(low, high, size=(5, k, d)), dtype=th.float32)}
    with th.no_grad():
        mean, _, _ = actor.get_action_dist_params(o)
        (h,) = actor.latent_pi(o["obs"])
        scaled = 2 * (o["sources"] - low) / (high - low) - 1
        f_agg = (actor.mu.theta_agg * scaled).mean(1)
        expected = th.atanh(f_agg.clamp(-PRE_TANH_LIMIT, PRE_TANH_LIMIT)) + actor.mu.aux(h)
    np.testing.assert_allclose(mean.numpy(), expected.numpy(), atol=1e-5)


def test_pre_tanh_clip_is_exact_and_passes_the_gradient_straight_through():
    a = th.tensor([[[-1.5, 0.3, 0.99, 0.5]], [[2.0, -0.2, 0.1, -0.99]]])  # (N=2, K=1, D=4)
    theta = th.tensor([[1.0, 2.0, 1.0, 1.9]], requires_grad=True)
    f_agg = (theta * a).mean(dim=1)
    clipped = f_agg.detach().clamp(-PRE_TANH_LIMIT, PRE_TANH_LIMIT)
    assert bool((f_agg.detach().abs() > PRE_TANH_LIMIT).any())  # (some values are clipped)
    out = to_pre_tanh_(f_agg)
    assert th.equal(out, th.atanh(clipped))  # exactly clip, then atanh
    out.sum().backward()
    # d atanh(clip(theta * a)) / d theta = a / (1 - clip^2): the clip's own derivative taken as 1
    np.testing.assert_allclose(theta.grad[0], (a[:, 0] / (1 - clipped ** 2)).sum(0), rtol=1e-6)
