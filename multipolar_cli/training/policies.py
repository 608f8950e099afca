"""SB3 policies whose actor is a transfer head over frozen sources (MULTIPOLAR, ablations, RPL, A2T).

The env must be wrapped in `SourceActions`, so observations are {"obs": s_t, "sources": A_t}:

    from stable_baselines3 import PPO
    from multipolar_cli.training.policies import MultipolarPolicy
    model = PPO(MultipolarPolicy, SourceActions(venv, bank), policy_kwargs=dict(net_arch=[64, 64]))

SB3's own forward / evaluate_actions / predict code runs unchanged. The features extractor gives
the pair (s_t, A_t); the MLP extractor maps it to the actor latent (h(s_t), A_t) and the critic
latent h_vf(s_t); the action net is the transfer head, F = head(h, A_t). The critic never sees A_t.
"""

from __future__ import annotations

import warnings

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import CategoricalDistribution, DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy, ContinuousCritic
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.utils import is_vectorized_box_observation
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor, SACPolicy
from torch import nn
from torch.distributions import Distribution as TorchDistribution

from multipolar_cli.training.heads import METHODS, policy_branches

Features = tuple[th.Tensor, th.Tensor]  # (s_t flattened, A_t of shape (N, K, D))


class SourceObsExtractor(BaseFeaturesExtractor):
    """{"obs": s_t, "sources": A_t} -> (s_t, A_t)."""

    def __init__(self, observation_space: spaces.Dict):
        self.obs_dim = int(np.prod(observation_space["obs"].shape))
        super().__init__(observation_space, features_dim=self.obs_dim)

    def forward(self, observations: dict[str, th.Tensor]) -> Features:
        return observations["obs"].flatten(1), observations["sources"]


class ObsOnlyExtractor(BaseFeaturesExtractor):
    """{"obs": s_t, "sources": A_t} -> s_t (for SAC's critics, which never see the sources)."""

    def __init__(self, observation_space: spaces.Dict):
        super().__init__(observation_space, features_dim=int(np.prod(observation_space["obs"].shape)))

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:
        return observations["obs"].flatten(1)


def preprocess_sources_obs(obs: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    """SB3's `preprocess_obs` for {"obs": s_t, "sources": A_t}, both flat float boxes (SourceActions),
    where it is `.float()` per key: without its per-key dispatch, a share of each forward at batch 8."""
    return {"obs": obs["obs"].float(), "sources": obs["sources"].float()}


def sources_obs_to_tensor(policy, observation) -> tuple[Any, bool]:
    """SB3's `obs_to_tensor` for {"obs": s_t, "sources": A_t}, both non-image boxes: the same copies,
    shape checks and tensors, without its generic dict path (a deepcopy of the dict, per-key
    dispatch), which costs SAC a share of every env step's `predict`."""
    if not (isinstance(observation, dict) and observation.keys() == {"obs", "sources"}):
        return BasePolicy.obs_to_tensor(policy, observation)
    space, device = policy.observation_space, policy.device  # (SB3's `device` walks the modules: once)
    out, vectorized = {}, False
    for key in ("obs", "sources"):
        x = np.array(observation[key])
        vectorized = is_vectorized_box_observation(x, space[key]) or vectorized  # (raises on a wrong shape)
        out[key] = th.as_tensor(x.reshape((-1, *space[key].shape)), device=device)
    return out, vectorized


def unchecked(dist: Distribution) -> Distribution:
    """The same SB3 distribution, building its torch distribution with validate_args=False.

    torch checks every parameter and every sample against its constraint by default: about ten small
    ops per forward, 40 % of a Categorical's cost at batch 8. The values are the same without them.
    What the checks would catch, NaN parameters from diverged weights, `FiniteWeights` catches at its
    next check, and `jobs._learn` reports as a divergence. Others (gSDE's) are left as they are.
    """
    if not isinstance(dist, (CategoricalDistribution, DiagGaussianDistribution)):  # (squashed: a subclass)
        return dist
    build = dist.proba_distribution

    def proba_distribution(*args, **kwargs):
        default = TorchDistribution._validate_args
        TorchDistribution.set_default_validate_args(False)
        try:
            build(*args, **kwargs)
        finally:
            TorchDistribution.set_default_validate_args(default)
        dist.distribution._validate_args = False  # log_prob reads the instance's flag when it is called
        return dist

    dist.proba_distribution = proba_distribution
    return dist


def set_mode(module: nn.Module, mode: bool) -> None:
    """`module.train(mode)` without `nn.Module.__setattr__` for each submodule's flag, ~1 us apiece: SAC
    switches its actor and critics (~40 modules) twice per env step, for acting and for its gradient
    step, which took ~2 % of a LunarLander step. The same flags; a class that overrides `train` gets
    its own call."""
    if not isinstance(mode, bool):
        raise ValueError("training mode is expected to be boolean")  # as nn.Module.train
    stack = [module]
    while stack:
        m = stack.pop()
        if type(m).train is not nn.Module.train:
            m.train(mode)
            continue
        m.__dict__["training"] = mode  # where nn.Module.__setattr__ puts a bool
        stack.extend(c for c in m._modules.values() if c is not None)


def _check_obs_space(observation_space: spaces.Space) -> None:
    if not isinstance(observation_space, spaces.Dict) or set(observation_space.spaces) != {"obs", "sources"}:
        raise ValueError("MULTIPOLAR policies need observations {'obs', 'sources'}: wrap the env in SourceActions")


def _head(method: str) -> tuple[type, dict]:
    if method not in METHODS:
        raise ValueError(f"unknown transfer method {method!r} (known: {', '.join(METHODS)})")
    return METHODS[method]


class PolicyBranches(nn.Module):
    """B MLPs over s_t with the baseline's hidden architecture: MULTIPOLAR reads one (F_aux's
    hidden layers), A2T two (base and attention networks), the state-independent ablation none."""

    def __init__(self, obs_dim: int, net_arch: list[int], activation_fn: type[nn.Module], n: int):
        super().__init__()
        self.nets = nn.ModuleList(nn.Sequential(*create_mlp(obs_dim, -1, list(net_arch), activation_fn))
                                  for _ in range(n))
        self.hidden_dim = (net_arch[-1] if net_arch else obs_dim) if n else 0

    def forward(self, s: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(net(s) for net in self.nets)


class SourcePassthroughMlp(nn.Module):
    """SB3's mlp_extractor role: actor latent (h(s_t), A_t), critic latent h_vf(s_t)."""

    def __init__(self, obs_dim: int, net_arch: Any, activation_fn: type[nn.Module], branches: int,
                 device: Any = "cpu"):
        super().__init__()
        pi_arch, vf_arch = (net_arch.get("pi", []), net_arch.get("vf", [])) if isinstance(net_arch, dict) \
            else (net_arch, net_arch)
        self.policy_net = PolicyBranches(obs_dim, pi_arch, activation_fn, branches).to(device)
        self.value_net = nn.Sequential(*create_mlp(obs_dim, -1, list(vf_arch), activation_fn)).to(device)
        self.hidden_dim_pi = self.policy_net.hidden_dim
        self.latent_dim_pi = self.hidden_dim_pi  # only sizes SB3's placeholder action net
        self.latent_dim_vf = vf_arch[-1] if vf_arch else obs_dim

    def forward(self, features: Features) -> tuple[tuple, th.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: Features) -> tuple[tuple[th.Tensor, ...], th.Tensor]:
        s, a = features
        return tuple(net(s) for net in self.policy_net.nets), a  # PolicyBranches.forward, one call less per step

    def forward_critic(self, features: Features) -> th.Tensor:
        return self.value_net(features[0])


class MultipolarPolicy(ActorCriticPolicy):
    """Actor-critic policy with a transfer head as its action net.

    :param method: "multipolar" (default), "rpl", "multipolar-fixed-agg", "multipolar-no-aux-state" or "a2t".
    Other arguments are ActorCriticPolicy's; `net_arch` is the MLP baseline's, used for F_aux and the critic.
    """

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Space, lr_schedule,
                 method: str = "multipolar", **kwargs: Any):
        _check_obs_space(observation_space)
        d = observation_space["sources"].shape[1]
        n = action_space.n if isinstance(action_space, spaces.Discrete) else get_action_dim(action_space)
        if d != n:
            raise ValueError(f"sources give {d} actions, the env takes {n}")
        self.method = method
        self.head_class, self.head_options = _head(method)
        kwargs.setdefault("features_extractor_class", SourceObsExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = SourcePassthroughMlp(self.features_extractor.obs_dim, self.net_arch,
                                                  self.activation_fn, policy_branches(self.method), self.device)

    def _build(self, lr_schedule) -> None:
        with warnings.catch_warnings():  # without a state branch (no-aux-state) SB3's own action net,
            warnings.filterwarnings("ignore", "Initializing zero-element tensors")  # replaced below, is 0 x D
            super()._build(lr_schedule)
        k, d = self.observation_space["sources"].shape
        # The transfer head replaces the plain linear action net SB3 just built; its own init
        # (theta_agg = 1, last layers with gain 0.01) must survive, so it comes after.
        self.action_net = self.head_class(self.mlp_extractor.hidden_dim_pi, k, d,
                                          discrete=isinstance(self.action_space, spaces.Discrete), **self.head_options)
        self.action_dist = unchecked(self.action_dist)
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    obs_to_tensor = sources_obs_to_tensor

    def extract_features(self, obs: dict[str, th.Tensor], features_extractor: BaseFeaturesExtractor | None = None):
        if not self.share_features_extractor:
            return super().extract_features(obs, features_extractor)
        return (features_extractor or self.features_extractor)(preprocess_sources_obs(obs))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["method"] = self.method
        return data


class MultipolarActor(Actor):
    """SAC actor whose mean (before tanh squashing) is a transfer head over the sources.

    Source actions are rescaled from the env's bounds to [-1, 1], SAC's squashed action space; the
    head runs with `pre_tanh=True`. The log-std stays SAC's state-dependent linear layer on F_aux's
    hidden features.
    """

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Box, net_arch: list[int],
                 features_extractor: nn.Module, features_dim: int, activation_fn: type[nn.Module] = nn.ReLU,
                 method: str = "multipolar", **kwargs: Any):
        super().__init__(observation_space, action_space, net_arch, features_extractor, features_dim,
                         activation_fn, **kwargs)
        if self.use_sde:
            raise ValueError("MULTIPOLAR's SAC actor does not support gSDE")
        self.method = method
        head_class, options = _head(method)
        obs_dim = features_extractor.obs_dim
        self.latent_pi = PolicyBranches(obs_dim, net_arch, activation_fn, policy_branches(method))
        hidden = self.latent_pi.hidden_dim
        k, d = observation_space["sources"].shape
        if d != get_action_dim(action_space):
            raise ValueError(f"sources give {d} actions, the env takes {get_action_dim(action_space)}")
        self.mu = head_class(hidden, k, d, pre_tanh=True, **options)
        # log-std from the first branch's features (the base / F_aux network), or s_t without one
        self.log_std = nn.Linear(hidden or obs_dim, d)
        self.action_dist = unchecked(self.action_dist)
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32))
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32))
        # 2 (a - low) / (high - low) - 1 as a * scale + offset: one op per forward, not five (and exact
        # for bounds of [-1, 1]); derived from the bounds, so not saved with the weights
        scale = 2.0 / (self.action_high - self.action_low)
        self.register_buffer("source_scale", scale, persistent=False)
        self.register_buffer("source_offset", -1.0 - self.action_low * scale, persistent=False)
        # bounds of [-1, 1] already are SAC's (LunarLander, the paper's SAC env): no op at all
        self.rescale = not (th.all(scale == 1) and th.all(self.source_offset == 0))

    def get_action_dist_params(self, obs):
        s, a = self.features_extractor(preprocess_sources_obs(obs))
        if self.rescale:
            a = th.addcmul(self.source_offset, a, self.source_scale)  # to SAC's [-1, 1]
        hs = self.latent_pi(s)
        mean = self.mu((hs, a))
        log_std = th.clamp(self.log_std(hs[0] if hs else s), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std, {}

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["method"] = self.method
        return data


class ObsOnlyCritic(ContinuousCritic):
    """SAC's twin critics on s_t alone: SB3's `preprocess_obs` would convert A_t too (three critic
    passes per env step), which `ObsOnlyExtractor` then drops."""

    def extract_features(self, obs: dict[str, th.Tensor], features_extractor: BaseFeaturesExtractor) -> th.Tensor:
        return features_extractor({"obs": obs["obs"].float()})


class MultipolarSACPolicy(SACPolicy):
    """SACPolicy with a `MultipolarActor`; the critics see s_t only.

    :param method: as for MultipolarPolicy.
    """

    def __init__(self, observation_space: spaces.Dict, action_space: spaces.Box, lr_schedule,
                 method: str = "multipolar", **kwargs: Any):
        _check_obs_space(observation_space)
        _head(method)
        self.method = method
        kwargs.setdefault("features_extractor_class", SourceObsExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    obs_to_tensor = sources_obs_to_tensor

    def set_training_mode(self, mode: bool) -> None:
        """SACPolicy's (the actor and critics; the target critics stay in eval mode), in `set_mode`'s
        one pass each."""
        set_mode(self.actor, mode)
        set_mode(self.critic, mode)
        self.__dict__["training"] = mode

    def make_actor(self, features_extractor: BaseFeaturesExtractor | None = None) -> MultipolarActor:
        actor_kwargs = self._update_features_extractor(self.actor_kwargs, features_extractor)
        return MultipolarActor(method=self.method, **actor_kwargs).to(self.device)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        extractor = ObsOnlyExtractor(self.observation_space)
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, extractor)
        return ObsOnlyCritic(**critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["method"] = self.method
        return data
