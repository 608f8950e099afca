"""SB3's rollout and replay buffers for {"obs": s_t, "sources": A_t}, minus one copy per minibatch.

SB3's `_get_samples` gathers each field by fancy indexing (a fresh array) and then copies it again
into a tensor (`to_torch`, `th.tensor`). Here the tensor shares the gathered array instead: the
same values and dtypes, one copy fewer per field, which at K = 16 is a third of a PPO minibatch's
sampling time (benchmarks/throughput.py). Transfer runs use these; plain `mlp` runs keep SB3's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, DictRolloutBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, DictRolloutBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from multipolar_cli.training.heads import SUM_K_INNERMOST


class _SharedToTorch:
    device: th.device

    def to_torch(self, array: np.ndarray, copy: bool = True) -> th.Tensor:
        # every caller, SB3's `_get_samples`, passes an array it has just gathered: no one else holds it
        return th.as_tensor(array, device=self.device)


class SourcesRolloutBuffer(_SharedToTorch, DictRolloutBuffer):
    """PPO's DictRolloutBuffer, its minibatch tensors sharing the gathered arrays; from K =
    SUM_K_INNERMOST sources on, A_t kept in (D, K) memory order under its (K, D) shape.

    Eq. 2's training form then sums over K innermost (`MultipolarHead.aggregate`). A minibatch's
    A_t is gathered here anyway, so it comes out (N, D, K)-contiguous at no cost, and the head's
    transpose of it is a view, where transposing a (256, 64, 2) minibatch would cost a copy (26 µs,
    what the form saves on one of its ops).
    """

    def reset(self) -> None:
        super().reset()
        a = self.observations["sources"]  # (n_steps, n_envs, K, D) zeros
        if a.shape[2] >= SUM_K_INNERMOST:  # their (D, K) twin instead
            self.observations["sources"] = np.zeros_like(a.swapaxes(-1, -2), order="C").swapaxes(-1, -2)

    @staticmethod
    def swap_and_flatten(arr: np.ndarray) -> np.ndarray:
        """SB3's (n_steps, n_envs, ...) -> (n_envs * n_steps, ...), A_t staying in (D, K) memory order."""
        if arr.ndim == 4 and arr.strides[-1] > arr.strides[-2]:
            return DictRolloutBuffer.swap_and_flatten(arr.swapaxes(-1, -2)).swapaxes(-1, -2)
        return DictRolloutBuffer.swap_and_flatten(arr)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DictRolloutBufferSamples:
        # SB3's, but A_t gathered from its memory order (a gather of a (K, D) view comes out C-ordered)
        obs = {key: self.to_torch(o[batch_inds]) for key, o in self.observations.items() if key != "sources"}
        a = self.observations["sources"]
        dk = a.strides[-1] > a.strides[-2]
        obs["sources"] = self.to_torch(a.swapaxes(-1, -2)[batch_inds]).transpose(1, 2) if dk else \
            self.to_torch(a[batch_inds])
        return DictRolloutBufferSamples(
            observations=obs,
            actions=self.to_torch(self.actions[batch_inds].astype(np.float32, copy=False)),
            old_values=self.to_torch(self.values[batch_inds].flatten()),
            old_log_prob=self.to_torch(self.log_probs[batch_inds].flatten()),
            advantages=self.to_torch(self.advantages[batch_inds].flatten()),
            returns=self.to_torch(self.returns[batch_inds].flatten()),
        )


class _PerKey:
    """A replay buffer's {key: array} as views of its joint array `joint`; what SB3's __init__ assigns
    (its own per-key arrays: np.zeros never written, so never memory) is dropped."""

    def __init__(self, joint: str):
        self.joint = joint

    def __get__(self, buffer: Any, owner: type | None = None) -> Any:
        joint = getattr(buffer, self.joint, None) if buffer is not None else None
        return {} if joint is None else buffer.per_key(joint)  # ({} while SB3's __init__ runs)

    def __set__(self, buffer: Any, value: Any) -> None:
        pass


def replay_buffer_class(observation_space: spaces.Dict) -> type[DictReplayBuffer]:
    """`SourcesReplayBuffer` where every key has one dtype (the float32 states and sources of every
    shipped env); SB3's own otherwise, as one joint dtype would round an int64 state in float64 or
    double float32 sources' memory beside float64 states."""
    same = len({np.dtype(space.dtype) for space in observation_space.spaces.values()}) == 1
    return SourcesReplayBuffer if same else DictReplayBuffer


class SourcesReplayBuffer(_SharedToTorch, DictReplayBuffer):
    """SAC's DictReplayBuffer with a transition's s_t and A_t side by side in one row, its sampled
    tensors sharing the gathered arrays; from K = SUM_K_INNERMOST sources on, A_t kept in (D, K)
    memory order under its (K, D) shape, as `SourcesRolloutBuffer` does and for the same reason.

    A sample draws random rows of a large buffer: each gathered row is a cache miss, and SB3 gathers
    one array per key. Here one gather per observation (s_t, then s_t+1) brings both keys, which are
    then split into the same dicts of the same values, drawn with the same random numbers as SB3's.
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Dict, action_space: spaces.Space,
                 device: th.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True):
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage,
                         handle_timeout_termination)
        self._keys, start = [], 0  # each key keeps a column range of the joint rows
        for key, space in observation_space.spaces.items():
            width = int(np.prod(space.shape))
            self._keys.append((key, slice(start, start + width), tuple(space.shape), np.dtype(space.dtype)))
            start += width
        sources = observation_space.spaces.get("sources")
        k = sources.shape[0] if sources is not None and len(sources.shape) == 2 else 0  # (K, D), as SourceActions
        self._dk = "sources" if k >= SUM_K_INNERMOST else None  # the key whose columns hold vec(A_t^T)
        # every key's dtype (`replay_buffer_class` picks this buffer only where they are one)
        dtype = np.result_type(*(space.dtype for space in observation_space.spaces.values()))
        self.joint_observations = np.zeros((self.buffer_size, self.n_envs, start), dtype=dtype)
        self.joint_next_observations = np.zeros((self.buffer_size, self.n_envs, start), dtype=dtype)

    # SB3's per-key arrays, as views of the joint ones (for readers such as the NaN diagnosis)
    observations = _PerKey("joint_observations")  # type: ignore[assignment]
    next_observations = _PerKey("joint_next_observations")  # type: ignore[assignment]

    def per_key(self, joint: np.ndarray) -> dict[str, np.ndarray]:
        """(..., width) joint rows -> {key: (..., *shape)} views (A_t's in (D, K) memory, see above)."""
        lead = joint.shape[:-1]
        return {key: joint[..., cols].reshape(*lead, *shape[::-1]).swapaxes(-1, -2) if key == self._dk else
                joint[..., cols].reshape(*lead, *shape) for key, cols, shape, _ in self._keys}

    def add(self, obs: dict[str, np.ndarray], next_obs: dict[str, np.ndarray], action: np.ndarray,
            reward: np.ndarray, done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        pos, n = self.pos, self.n_envs
        for joint, o in ((self.joint_observations, obs), (self.joint_next_observations, next_obs)):
            np.concatenate([(o[key].reshape(n, *shape).swapaxes(-1, -2) if key == self._dk else o[key]).reshape(n, -1)
                            for key, _, shape, _ in self._keys], axis=1, out=joint[pos])
        # the rest as SB3's DictReplayBuffer.add (assignments copy: nothing is kept by reference)
        self.actions[pos] = action.reshape((self.n_envs, self.action_dim))
        self.rewards[pos] = reward
        self.dones[pos] = done
        if self.handle_timeout_termination:
            self.timeouts[pos] = [info.get("TimeLimit.truncated", False) for info in infos]
        self.pos = pos + 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DictReplayBufferSamples:
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))  # as SB3, the same draw
        obs, next_obs = (self._normalize_obs(self._split(joint[batch_inds, env_indices]), env)
                         for joint in (self.joint_observations, self.joint_next_observations))
        return DictReplayBufferSamples(
            observations={key: self.to_torch(v) for key, v in obs.items()},
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations={key: self.to_torch(v) for key, v in next_obs.items()},
            dones=self.to_torch(self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices]))
            .reshape(-1, 1),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)),
        )

    def _split(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """(B, width) gathered rows -> {key: (B, *shape)}, each a fresh array of its own dtype, contiguous
        in its memory order (A_t's (D, K) kept)."""
        return {key: np.ascontiguousarray(v.swapaxes(-1, -2), dtype=dtype).swapaxes(-1, -2) if key == self._dk else
                np.ascontiguousarray(v, dtype=dtype)
                for (key, v), (_, _, _, dtype) in zip(self.per_key(rows).items(), self._keys)}
