"""Equations 2-3 against hand-computed numbers, in the discrete and the continuous form."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from multipolar_cli.training.heads import MultipolarHead


def make_head(k, d, h, **opts):
    head = MultipolarHead(h, k, d, **opts)
    return head


def latent(h_vals, a_vals):
    """The actor latent a head reads: ((h,), A_t)."""
    h = th.tensor(np.asarray(h_vals), dtype=th.float32)
    a = th.tensor(np.asarray(a_vals), dtype=th.float32)
    return (h,), a


def test_initial_state_is_ones_and_small_residual():
    head = make_head(4, 3, 8)
    assert th.equal(head.theta_agg, th.ones(4, 3))
    assert head.theta_agg.requires_grad
    # orthogonal init with gain 0.01: rows of norm 0.01
    assert th.allclose(head.aux.weight.norm(dim=1), th.full((3,), 0.01), atol=1e-6)
    assert th.equal(head.aux.bias, th.zeros(3))


def test_discrete_one_hot_aggregation_by_hand():
    head = make_head(2, 3, 2)
    with th.no_grad():
        head.theta_agg.copy_(th.tensor([[1.0, 2.0, 0.5], [0.0, 1.0, 3.0]]))
        head.aux.weight.copy_(th.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
        head.aux.bias.copy_(th.tensor([0.1, 0.2, 0.3]))
    # source 1 picks action 0, source 2 picks action 2 (one-hot rows)
    x = latent([[0.5, -1.0]], [[[1, 0, 0], [0, 0, 1]]])
    # F_agg = 1/2 * ([1,0,0] + [0,0,3]) = [0.5, 0, 1.5]; F_aux = [0.5+0.1, -1+0.2, -0.5+0.3]
    expected = th.tensor([[0.5 + 0.6, 0.0 - 0.8, 1.5 - 0.2]])
    assert th.allclose(head(x), expected, atol=1e-6)


def test_continuous_aggregation_by_hand():
    head = make_head(3, 2, 1)
    with th.no_grad():
        head.theta_agg.copy_(th.tensor([[1.0, -1.0], [2.0, 0.0], [0.5, 4.0]]))
        head.aux.weight.copy_(th.tensor([[2.0], [-3.0]]))
        head.aux.bias.zero_()
    a = [[[0.2, -0.4], [0.6, 1.0], [-1.0, 0.5]], [[0.0, 0.0], [1.0, 1.0], [1.0, -1.0]]]
    x = latent([[0.1], [-0.2]], a)
    # row 0: theta*A = [[0.2, 0.4], [1.2, 0], [-0.5, 2.0]] -> mean [0.3, 0.8]; aux [0.2, -0.3]
    # row 1: theta*A = [[0, 0], [2, 0], [0.5, -4]] -> mean [2.5/3, -4/3]; aux [-0.4, 0.6]
    expected = th.tensor([[0.5, 0.5], [2.5 / 3 - 0.4, -4 / 3 + 0.6]])
    assert th.allclose(head(x), expected, atol=1e-6)


def test_untrained_head_is_mean_of_sources_when_residual_is_zero(rng):
    head = make_head(5, 4, 16)
    with th.no_grad():
        head.aux.weight.zero_()
    a = rng.normal(size=(7, 5, 4))
    x = latent(rng.normal(size=(7, 16)), a)
    assert th.allclose(head(x), th.tensor(a.mean(axis=1), dtype=th.float32), atol=1e-6)


def test_fixed_agg_ablation_keeps_ones_out_of_the_optimiser():
    head = make_head(3, 2, 4, adaptive_agg=False)
    assert "theta_agg" not in dict(head.named_parameters())
    assert th.equal(head.theta_agg, th.ones(3, 2))


def test_state_independent_residual_ablation(rng):
    head = make_head(2, 2, 3, state_aux=False)
    with th.no_grad():
        head.aux_bias.copy_(th.tensor([0.25, -0.5]))
    a = [[[1.0, 0.0], [0.0, 1.0]]] * 2
    x = latent([[1.0, 2.0, 3.0], [-9.0, 4.0, 0.0]], a)
    out = head(x)
    assert th.allclose(out, th.tensor([[0.75, 0.0], [0.75, 0.0]]), atol=1e-6)  # no dependence on h


def test_gradients_reach_theta_agg_per_source_and_action():
    head = make_head(2, 2, 1)
    x = latent([[0.0]], [[[1.0, 0.0], [0.0, 3.0]]])
    head(x).sum().backward()
    # dF_j / dtheta_kj = A_kj / K
    assert th.allclose(head.theta_agg.grad, th.tensor([[0.5, 0.0], [0.0, 1.5]]))


@pytest.mark.parametrize("k", [1, 4, 64])
def test_shapes(k, rng):
    head = make_head(k, 3, 8)
    x = latent(rng.normal(size=(5, 8)), rng.normal(size=(5, k, 3)))
    assert head(x).shape == (5, 3)


@pytest.mark.parametrize("opts", [{}, {"pre_tanh": True}, {"state_aux": False}, {"adaptive_agg": False}])
def test_acting_form_without_grad_follows_theta_agg_through_training(rng, opts):
    """Without grad (PPO's rollouts, evaluation) Eq. 2 runs as one matmul with a cached matrix: it must
    give the training form's numbers, and see every optimiser step on theta_agg (in place, foreach Adam).
    SAC's heads act with the training form itself."""
    k, d, n = 5, 3, 32
    head = make_head(k, d, 6, **opts)
    x = latent(rng.normal(size=(n, 6)), rng.uniform(-0.9, 0.9, size=(n, k, d)))
    opt = th.optim.Adam(head.parameters(), lr=0.05, foreach=True)
    for _ in range(3):
        with th.no_grad():
            acting = head(x)
        np.testing.assert_allclose(acting.numpy(), head(x).detach().numpy(), atol=1e-6)
        if opts.get("pre_tanh"):  # SAC acts with the training form itself (theta_agg moves every step)
            assert th.equal(acting, head(x))
        loss = (head(x) - 1.0).pow(2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with th.no_grad():
        after = head(x)
    if opts.get("adaptive_agg", True):
        assert not th.allclose(head.agg_matrix().diagonal(), th.ones(d) / k)  # rebuilt after the steps
    np.testing.assert_allclose(after.numpy(), head(x).detach().numpy(), atol=1e-6)


@pytest.mark.parametrize("k,d", [(1, 1), (4, 2), (7, 3)])
def test_agg_matrix_is_the_stacked_diagonals_of_theta_over_k(rng, k, d):
    head = make_head(k, d, 4)
    with th.no_grad():  # negative entries too: an unconstrained theta_agg can go below 0
        head.theta_agg.copy_(th.tensor(rng.uniform(-2, 2, size=(k, d)), dtype=th.float32))
    ref = th.cat([th.diag(t) for t in head.theta_agg.detach() / k])  # [diag(theta_1); ...; diag(theta_K)] / K
    assert th.equal(head.agg_matrix(), ref)
    a = th.tensor(rng.normal(size=(9, k, d)), dtype=th.float32)
    np.testing.assert_allclose((a.flatten(1) @ head.agg_matrix()).numpy(),
                               head.aggregate(a).detach().numpy(), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("k,d", [(4, 2), (15, 3), (16, 1), (16, 2), (16, 16), (20, 1), (64, 2)])
@pytest.mark.parametrize("layout", ["k_d", "d_k"])
def test_the_training_form_is_eq2_with_its_gradient_whatever_the_memory_order(rng, k, d, layout):
    """Below and from SUM_K_INNERMOST on, and over A_t in either memory order (the rollout buffer's
    (D, K) one from K = 16 on): 1/K sum_k theta_k * a_k, and d/dtheta = mean over the batch of a / K."""
    head = make_head(k, d, 8)
    with th.no_grad():
        head.theta_agg.copy_(th.as_tensor(rng.normal(size=(k, d)), dtype=th.float32))
    a = th.as_tensor(rng.normal(size=(32, k, d)), dtype=th.float32)
    if layout == "d_k":
        a = a.transpose(1, 2).contiguous().transpose(1, 2)
    f = head.aggregate(a)
    expected = (head.theta_agg.detach().double()[None] * a.double()).sum(1) / k
    np.testing.assert_allclose(f.detach().numpy(), expected.numpy(), rtol=1e-5, atol=1e-6)
    w = th.as_tensor(rng.normal(size=(32, d)), dtype=th.float32)
    (f * w).sum().backward()
    np.testing.assert_allclose(head.theta_agg.grad.numpy(), ((w.double()[:, None, :] * a.double()).sum(0) / k).numpy(),
                               rtol=1e-5, atol=1e-6)
    # the same numbers from either memory order: a run's rounding does not depend on who gathered A_t
    other = a.contiguous() if layout == "d_k" else a.transpose(1, 2).contiguous().transpose(1, 2)
    assert th.equal(head.aggregate(other), f)
