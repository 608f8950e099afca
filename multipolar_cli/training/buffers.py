"""SB3's rollout and replay buffers for {"obs": s_t, "sources": A_t}, minus one copy per minibatch.

SB3's `_get_samples` gathers each field by fancy indexing (a fresh array) and then copies it again
into a tensor (`to_torch`, `th.tensor`). Here the tensor shares the gathered array instead: the
same values and dtypes, one copy fewer per field, which at K = 16 is a third of a PPO minibatch's
sampling time (benchmarks/throughput.py). Transfer runs use these; plain `mlp` runs keep SB3's.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, DictRolloutBuffer


class _SharedToTorch:
    device: th.device

    def to_torch(self, array: np.ndarray, copy: bool = True) -> th.Tensor:
        # every caller, SB3's `_get_samples`, passes an array it has just gathered: no one else holds it
        return th.as_tensor(array, device=self.device)


class SourcesRolloutBuffer(_SharedToTorch, DictRolloutBuffer):
    """PPO's DictRolloutBuffer, its minibatch tensors sharing the gathered arrays."""


class SourcesReplayBuffer(_SharedToTorch, DictReplayBuffer):
    """SAC's DictReplayBuffer, its sampled tensors sharing the gathered arrays."""
