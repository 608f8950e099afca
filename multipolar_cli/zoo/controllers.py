"""Python controllers as sources: a hand-written deterministic policy is a batched callable.

    from gymnasium import spaces
    from multipolar_cli.zoo.controllers import Controller

    def balance(obs):                      # (N, 4) observations -> (N,) actions
        x, x_dot, theta, theta_dot = obs.T
        return (theta + 0.5 * theta_dot + 0.05 * x + 0.1 * x_dot > 0).astype(np.int64)

    CONTROLLER = Controller("cartpole-pd", family="cartpole", act=balance,
                            observation_shape=(4,), action_space=spaces.Discrete(2))

Reference it as `py:mypackage.module:CONTROLLER`, or register it under the entry-point group
`multipolar.sources` (`[project.entry-points."multipolar.sources"] cartpole-pd = "mypackage.module:CONTROLLER"`)
and reference it as `plugin:cartpole-pd`. The source bank calls `act` once per env step for all envs
(discrete actions become one-hot, box actions are clipped to the declared bounds). A controller is
code: it is imported, never stored in a zoo or pickled into a run; a run records its reference, its
package version and a hash of its module's source file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces

ENTRY_POINTS = "multipolar.sources"


@dataclass(frozen=True)
class Controller:
    name: str
    family: str  # the env family it acts in, e.g. "cartpole"
    act: Callable[[np.ndarray], np.ndarray]  # (N, obs_dim) raw observations -> (N,) or (N, D) actions
    observation_shape: tuple[int, ...]
    action_space: spaces.Discrete | spaces.Box
    description: str = ""
    # the instance it was tuned for, if any ({name: value}); None: meant for every instance
    tuned_for: dict[str, float] | None = field(default=None)

    def __post_init__(self) -> None:
        if not callable(self.act):
            raise ValueError(f"controller {self.name}: act is not callable")
        if not isinstance(self.action_space, (spaces.Discrete, spaces.Box)):
            raise ValueError(f"controller {self.name}: action_space must be a gymnasium Discrete or Box")
        if isinstance(self.action_space, spaces.Box) and not (
                np.all(np.isfinite(self.action_space.low)) and np.all(np.isfinite(self.action_space.high))):
            raise ValueError(f"controller {self.name}: box action bounds must be finite")
        if len(self.observation_shape) != 1 or self.observation_shape[0] < 1:
            raise ValueError(f"controller {self.name}: observation_shape must be (obs_dim,)")

    @property
    def obs_dim(self) -> int:
        return int(self.observation_shape[0])

    @property
    def discrete(self) -> bool:
        return isinstance(self.action_space, spaces.Discrete)

    @property
    def action_dim(self) -> int:
        return int(self.action_space.n) if self.discrete else int(np.prod(self.action_space.shape))

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """(N, obs_dim) -> (N, D) float32: one-hot for discrete actions, clipped to the bounds for box ones."""
        a = np.asarray(self.act(obs))
        n = len(obs)
        if self.discrete:
            a = a.reshape(n)
            if not np.issubdtype(a.dtype, np.integer) and not np.all(a == np.round(a)):
                raise ValueError(f"controller {self.name} returned non-integer discrete actions")
            idx = a.astype(np.int64)
            if np.any((idx < 0) | (idx >= self.action_dim)):
                raise ValueError(f"controller {self.name} returned an action outside 0..{self.action_dim - 1}")
            return np.eye(self.action_dim, dtype=np.float32)[idx]
        a = a.reshape(n, self.action_dim).astype(np.float32)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"controller {self.name} returned a NaN or infinite action")
        return np.clip(a, self.action_space.low.astype(np.float32), self.action_space.high.astype(np.float32))
