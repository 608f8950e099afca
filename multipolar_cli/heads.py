"""Action heads that combine the sources' actions A_t with a learned state-dependent part.

Every head maps the actor latent [h(s_t), vec(A_t)] to F(s_t) in R^D, which the policy then reads
as softmax logits (discrete), the Gaussian mean (PPO) or the pre-squash mean (SAC).
"""

from __future__ import annotations

import numpy as np
import torch as th
from torch import nn

TANH_EPS = 1e-6  # as SB3's TanhBijector: keeps atanh finite at the action bounds


class TransferHead(nn.Module):
    """Base: splits the actor latent into h (the policy MLP's features) and A_t (N, K, D)."""

    def __init__(self, hidden_dim: int, n_sources: int, action_dim: int):
        super().__init__()
        self.hidden_dim, self.n_sources, self.action_dim = hidden_dim, n_sources, action_dim

    def split(self, latent: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        h = latent[:, : self.hidden_dim]
        a = latent[:, self.hidden_dim :].reshape(-1, self.n_sources, self.action_dim)
        return h, a


class MultipolarHead(TransferHead):
    """MULTIPOLAR (Barekatain et al., IJCAI 2020), equations 2 and 3.

        F_agg(s_t) = 1/K * 1^K (theta_agg ⊙ A_t)           theta_agg in R^{K x D}, initialised to ones
        F(s_t)     = F_agg(s_t) + F_aux(s_t)

    F_aux's hidden layers are the policy MLP (the MLP baseline's architecture); its last layer is
    `aux`, orthogonally initialised with gain 0.01 so an untrained target acts as the mean of its
    sources. Ablations: `adaptive_agg=False` keeps theta_agg at ones; `state_aux=False` replaces
    F_aux by a trainable state-independent vector (initialised to zeros).

    `pre_tanh=True` (SAC, whose actions are tanh(F) with A_t rescaled to [-1, 1]) aggregates in
    action space and moves only the aggregate into pre-squash space:
        F(s_t) = atanh(clip(F_agg(s_t), -1 + eps, 1 - eps)) + F_aux(s_t)
    so tanh(F) = F_agg exactly while F_aux = 0: an untrained target acts as the mean of its sources.
    """

    def __init__(self, hidden_dim: int, n_sources: int, action_dim: int,
                 adaptive_agg: bool = True, state_aux: bool = True, pre_tanh: bool = False):
        super().__init__(hidden_dim, n_sources, action_dim)
        self.pre_tanh = pre_tanh
        ones = th.ones(n_sources, action_dim)
        if adaptive_agg:
            self.theta_agg = nn.Parameter(ones)
        else:
            self.register_buffer("theta_agg", ones)
        self.state_aux = state_aux
        if state_aux:
            self.aux = nn.Linear(hidden_dim, action_dim)
            nn.init.orthogonal_(self.aux.weight, gain=0.01)
            nn.init.zeros_(self.aux.bias)
        else:
            self.aux_bias = nn.Parameter(th.zeros(action_dim))

    def aggregate(self, a: th.Tensor) -> th.Tensor:
        return (self.theta_agg * a).mean(dim=1)  # Eq. 2

    def residual(self, h: th.Tensor) -> th.Tensor:
        return self.aux(h) if self.state_aux else self.aux_bias.expand(h.shape[0], -1)

    def forward(self, latent: th.Tensor) -> th.Tensor:
        h, a = self.split(latent)
        f_agg = self.aggregate(a)
        if self.pre_tanh:
            f_agg = th.atanh(f_agg.clamp(-1.0 + TANH_EPS, 1.0 - TANH_EPS))
        return f_agg + self.residual(h)  # Eq. 3


# method name -> (head class, its options). "rpl" is MULTIPOLAR with K = 1 (paper section 4.1).
METHODS: dict[str, tuple[type[TransferHead], dict]] = {
    "multipolar": (MultipolarHead, {}),
    "rpl": (MultipolarHead, {}),
    "multipolar-fixed-agg": (MultipolarHead, {"adaptive_agg": False}),
    "multipolar-no-aux-state": (MultipolarHead, {"state_aux": False}),
}

ALL_METHODS = ("mlp", *METHODS)


def head_needs_state(method: str) -> bool:
    cls, opts = METHODS[method]
    return opts.get("state_aux", True)


def theta_agg(head: nn.Module) -> np.ndarray | None:
    t = getattr(head, "theta_agg", None)
    return None if t is None else t.detach().cpu().numpy().copy()
