"""Action heads that combine the sources' actions A_t with learned state-dependent parts.

Every head maps the actor latent ((h_1(s_t), ..., h_B(s_t)), A_t) (B = `branches` hidden feature
vectors, each from its own MLP over s_t with the baseline's architecture; A_t of shape (N, K, D)) to
F(s_t) in R^D,
which the policy then reads as softmax logits (discrete), the Gaussian mean (PPO) or the pre-squash
mean (SAC, `pre_tanh=True`: A_t is then rescaled to [-1, 1], SAC's squashed action space).
"""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

# An aggregate within 2 % of an action bound maps to atanh(0.98) = 2.3, not to atanh(1 - 1e-6) = 7.3:
# at 7 SAC's Gaussian (std ~1 at the start) would sample only saturated actions in that dimension,
# and tanh's gradient there is ~1e-6. Sources of SAC often sit at their bounds.
PRE_TANH_LIMIT = 0.98


def to_pre_tanh_(x: th.Tensor) -> th.Tensor:
    """An action in [-1, 1] as the pre-squash value whose tanh it is, within ±PRE_TANH_LIMIT.

    The clip passes gradients straight through, so theta_agg keeps learning where the aggregate
    lies beyond the limit (or beyond the bounds, theta_agg being unconstrained). It clips `x` in
    place, through a detached alias that autograd does not record: one op, not the three of
    x + (clip(x) - x).detach(), and exactly clip(x). So `x` must be a fresh result whose own
    backward does not read it (a sum, a mean, a matmul), as every caller's is. Without grad (acting,
    targets, the ONNX export, whose tracer would not see a write through an alias) the plain clip.
    """
    if not th.is_grad_enabled():
        return th.atanh(x.clamp(-PRE_TANH_LIMIT, PRE_TANH_LIMIT))
    x.detach().clamp_(-PRE_TANH_LIMIT, PRE_TANH_LIMIT)
    return th.atanh(x)


# From this many sources on, Eq. 2's training form sums over K innermost (`MultipolarHead.aggregate`):
# at batch 256 its forward and backward took 0.92x the (N, K, D) form's time at K = 16, 0.58x at 64,
# 1.09-1.16x at K = 4-12 (2026-12-22)
SUM_K_INNERMOST = 16


def small_linear(n_in: int, n_out: int) -> nn.Linear:
    """A last layer with orthogonal init, gain 0.01 (SB3's action-net init): outputs start near 0."""
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain=0.01)
    nn.init.zeros_(layer.bias)
    return layer


Latent = tuple[tuple[th.Tensor, ...], th.Tensor]  # ((h_1, ..., h_B), A_t)


class TransferHead(nn.Module):
    """`discrete`: A_t holds one-hot actions and F(s_t) is read as softmax logits."""

    branches = 1  # hidden feature vectors of s_t the head reads

    def __init__(self, hidden_dim: int, n_sources: int, action_dim: int, pre_tanh: bool = False,
                 discrete: bool = False):
        super().__init__()
        self.hidden_dim, self.n_sources, self.action_dim = hidden_dim, n_sources, action_dim
        self.pre_tanh, self.discrete = pre_tanh, discrete


class MultipolarHead(TransferHead):
    """MULTIPOLAR (Barekatain et al., IJCAI 2020), equations 2 and 3.

        F_agg(s_t) = 1/K * 1^K (theta_agg ⊙ A_t)           theta_agg in R^{K x D}, initialised to ones
        F(s_t)     = F_agg(s_t) + F_aux(s_t)

    F_aux's hidden layers are the policy MLP (the MLP baseline's architecture); its last layer is
    `aux`, orthogonally initialised with gain 0.01 so an untrained target acts as the mean of its
    sources. Ablations: `adaptive_agg=False` keeps theta_agg at ones; `state_aux=False` replaces
    F_aux by a trainable state-independent vector (initialised to zeros).

    With `pre_tanh=True` (SAC) the aggregate, an action, is moved into pre-squash space:
        F(s_t) = atanh(clip(F_agg(s_t), -0.98, 0.98)) + F_aux(s_t)
    so tanh(F) = F_agg while F_aux = 0: an untrained target acts as the mean of its sources
    (wherever that mean lies within 98 % of the action range).
    """

    def __init__(self, hidden_dim: int, n_sources: int, action_dim: int, pre_tanh: bool = False,
                 discrete: bool = False, adaptive_agg: bool = True, state_aux: bool = True):
        super().__init__(hidden_dim, n_sources, action_dim, pre_tanh, discrete)
        ones = th.ones(n_sources, action_dim)
        if adaptive_agg:
            self.theta_agg = nn.Parameter(ones)
        else:
            self.register_buffer("theta_agg", ones)
        self.state_aux = state_aux
        if state_aux:
            self.aux = small_linear(hidden_dim, action_dim)
        else:
            self.aux_bias = nn.Parameter(th.zeros(action_dim))

    def aggregate(self, a: th.Tensor) -> th.Tensor:
        """Eq. 2. From K = SUM_K_INNERMOST on, summed with A_t and theta_agg as (N, D, K) and (D, K):
        with K innermost torch vectorises the product, the sum and their backward, where over (N, K, D),
        D = 2 innermost, it loops per element (1.7x the time at K = 64). PPO's rollout buffer and SAC's
        replay buffer keep A_t so (`buffers`), and the transpose is then a view. Below it, the two extra autograd
        nodes cost more than the loops: the form over (N, K, D) as it reads."""
        if self.n_sources < SUM_K_INNERMOST:  # (contiguous: the same rounding whatever A_t's memory order)
            return (self.theta_agg * a.contiguous()).mean(dim=1)
        a_dk = a.transpose(1, 2).contiguous()
        return (a_dk * self.theta_agg.t().contiguous()).sum(dim=2) / self.n_sources

    def agg_matrix(self) -> th.Tensor:
        """Eq. 2 as a matrix, F_agg = vec(A_t) @ M with M = [diag(theta_1); ...; diag(theta_K)] / K, of
        shape (K*D, D); detached, and rebuilt only when theta_agg has changed, in place (an optimiser step,
        `load_state_dict`) or replaced. A write through `theta_agg.data` is not seen (it skips torch's
        version counter): write under `torch.no_grad()` instead."""
        theta = self.theta_agg
        key = (theta.data_ptr(), theta._version)
        if getattr(self, "_agg_key", None) != key:
            k, d = theta.shape
            # (not theta / K written into a zero matrix's diagonal view: ONNX's tracer drops that write)
            with th.no_grad():
                self._agg = ((theta / k)[:, :, None] * th.eye(d, dtype=theta.dtype)).reshape(k * d, d)
            self._agg_key = key
        return self._agg

    def residual(self, hs: tuple[th.Tensor, ...]) -> th.Tensor:
        return self.aux(hs[0]) if self.state_aux else self.aux_bias  # (broadcast over the batch)

    def forward(self, latent: Latent) -> th.Tensor:
        hs, a = latent
        if not th.is_grad_enabled() and not self.pre_tanh:
            # acting (PPO's rollouts, evaluation): Eqs. 2-3 as one matmul with the cached M, at half the
            # cost of the forms below; equal to them up to float32 rounding (the order of the sum)
            return th.addmm(self.residual(hs), a.flatten(1), self.agg_matrix())
        # SAC acts with the training form: its theta_agg changes with every gradient step, so M would be
        # rebuilt for nearly every call (the fixed-agg ablation's would not, but it keeps the one form,
        # which its acting then matches bit for bit)
        f_agg = self.aggregate(a)
        if self.pre_tanh:
            f_agg = to_pre_tanh_(f_agg)
        return f_agg + self.residual(hs)  # Eq. 3


class A2THead(TransferHead):
    """A2T (Rajendran et al., ICLR 2017) with deterministic sources, as the MULTIPOLAR paper uses it.

        w(s_t) = softmax(W_att h_att(s_t) + b_att)                   in the simplex over K + 1

    Discrete actions (`mix="distribution"`, Rajendran et al.'s form): the policy is the mixture of
    the sources' action distributions (one-hot: deterministic) and the base network's softmax,

        π(·|s_t) = sum_i w_i(s_t) onehot(a_i(s_t)) + w_{K+1}(s_t) softmax(base(s_t)),

    returned as logits log π, so all attention on source i acts as source i with probability 1.
    `mix="logits"` (method `a2t-logits`) instead reads the same weighted sum of one-hot actions and
    base logits as logits. Continuous actions: the weighted sum of the source actions and the base
    output is the Gaussian mean (PPO); for SAC (`pre_tanh=True`) the base output is squashed into
    [-1, 1] like the rescaled source actions and the combination moved to pre-squash space,
    mean = atanh(clip(F)).

    Branch 1 is the base network (the MLP baseline: its hidden layers, then `base`); branch 2 the
    attention network (the same hidden architecture, then `attention` with K + 1 outputs). Both last
    layers start near zero, so the initial weights are uniform.
    """

    branches = 2

    def __init__(self, hidden_dim: int, n_sources: int, action_dim: int, pre_tanh: bool = False,
                 discrete: bool = False, mix: str = "distribution"):
        super().__init__(hidden_dim, n_sources, action_dim, pre_tanh, discrete)
        if mix not in ("distribution", "logits"):
            raise ValueError(f"unknown A2T mix {mix!r}")
        self.mix = mix
        self.base = small_linear(hidden_dim, action_dim)
        self.attention = small_linear(hidden_dim, n_sources + 1)

    def weights(self, h_att: th.Tensor) -> th.Tensor:
        return th.softmax(self.attention(h_att), dim=-1)

    def forward(self, latent: Latent) -> th.Tensor:
        (h_base, h_att), a = latent
        base = self.base(h_base)
        if self.pre_tanh:
            base = th.tanh(base)
        elif self.discrete and self.mix == "distribution":
            base = th.softmax(base, dim=-1)
        candidates = th.cat([a, base[:, None, :]], dim=1)  # (N, K + 1, D)
        f = (self.weights(h_att)[..., None] * candidates).sum(dim=1)
        if self.discrete and self.mix == "distribution":
            # log of a distribution is a valid logit vector; the floor keeps log 0 (a source's
            # zero-probability actions under full attention) finite for the entropy and its gradient
            return th.log(f.clamp_min(th.finfo(f.dtype).tiny))
        return to_pre_tanh_(f) if self.pre_tanh else f


# method name -> (head class, its options). "rpl" is MULTIPOLAR with K = 1 (paper section 4.1).
METHODS: dict[str, tuple[type[TransferHead], dict]] = {
    "multipolar": (MultipolarHead, {}),
    "rpl": (MultipolarHead, {}),
    "multipolar-fixed-agg": (MultipolarHead, {"adaptive_agg": False}),
    "multipolar-no-aux-state": (MultipolarHead, {"state_aux": False}),
    "a2t": (A2THead, {}),
    "a2t-logits": (A2THead, {"mix": "logits"}),
}

ALL_METHODS = ("mlp", *METHODS)


def policy_branches(method: str) -> int:
    """How many MLPs over s_t the head reads: 0 when F_aux is state-independent."""
    cls, opts = METHODS[method]
    return cls.branches if opts.get("state_aux", True) else 0


def theta_agg(head: nn.Module) -> np.ndarray | None:
    t = getattr(head, "theta_agg", None)
    return None if t is None else t.detach().cpu().numpy().copy()
