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

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np
from gymnasium import spaces

from multipolar_cli.errors import UserError

ENTRY_POINTS = "multipolar.sources"

# seconds after which the preflight says which controller it still waits for (a hang shows nothing else)
SLOW_SECONDS = 10.0

log = logging.getLogger(__name__)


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
        # what `actions` reads on every env step, worked out once (the dataclass is frozen)
        box = isinstance(self.action_space, spaces.Box)
        object.__setattr__(self, "_dim", int(np.prod(self.action_space.shape)) if box else int(self.action_space.n))
        if box:
            object.__setattr__(self, "_low", self.action_space.low.astype(np.float64).reshape(-1))
            object.__setattr__(self, "_high", self.action_space.high.astype(np.float64).reshape(-1))

    @property
    def obs_dim(self) -> int:
        return int(self.observation_shape[0])

    @property
    def discrete(self) -> bool:
        return isinstance(self.action_space, spaces.Discrete)

    @property
    def action_dim(self) -> int:
        return self._dim

    def actions(self, obs: np.ndarray) -> np.ndarray:
        """(N, obs_dim) -> (N, D) float32: one-hot for discrete actions, clipped to the bounds for box ones.
        The controller failing or breaking its contract is a `ControllerError`, one line naming it."""
        try:
            a = np.asarray(self.act(obs))
        except Exception as e:  # noqa: BLE001 - the user's code: any failure is one line naming the controller
            first = str(e).strip().splitlines()
            hint = " (its observations are read-only: a controller must not change them)" \
                if isinstance(e, ValueError) and "read-only" in str(e) else ""
            self._refuse(obs, f"failed: {type(e).__name__}{': ' + first[0][:200] if first else ''}{hint}")
        n, d = len(obs), self._dim
        if a.dtype.kind not in "biuf":  # None, strings, objects, complex numbers: not actions
            what = "None" if a.dtype == object and a.ndim == 0 and a.item() is None else \
                "complex numbers" if a.dtype.kind == "c" else f"values of dtype {a.dtype} (not numbers)"
            self._refuse(obs, f"returned {what} for {n} observations")
        discrete = self._low is None
        if a.size != (n if discrete else n * d) or (a.ndim and a.shape[0] != n):
            want = (n,) if discrete else (n, d)
            self._refuse(obs, f"returned an array of shape {a.shape} for {n} observations, not {want}"
                              f"{' or (N,)' if not discrete and d == 1 else ''}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            self._refuse(obs, "returned a NaN or infinite action")
        if discrete:
            a = a.reshape(n)
            if a.dtype.kind == "f" and not np.all(a == np.round(a)):
                self._refuse(obs, "returned non-integer discrete actions")
            if np.any((a < 0) | (a >= d)):
                self._refuse(obs, f"returned an action outside 0..{d - 1}")
            return np.eye(d, dtype=np.float32)[a.astype(np.int64)]
        # clipped before the cast: a finite float64 beyond float32's range is a bound, not infinity
        return np.clip(a.reshape(n, d), self._low, self._high).astype(np.float32)

    _low = None  # box bounds as float64 (set in __post_init__); None for discrete actions
    _high = None

    def _refuse(self, obs: np.ndarray, what: str) -> NoReturn:
        """Raise for `what` the controller did: the env's fault if the observations it got were not finite
        (a simulation out of range), else the controller's."""
        try:
            finite = bool(np.all(np.isfinite(obs)))
        except TypeError:
            finite = True
        if not finite:
            raise UserError(f"the environment gave NaN or infinite observations (controller {self.name} then {what}):"
                            f" its parameters may take the simulation out of range") from None
        raise ControllerError(f"controller {self.name} {what}") from None


class ControllerError(UserError):
    """A controller raised, or returned what is not actions for the observations it was given."""


PREFLIGHT_ROWS = 8  # real observations a controller is tried on before anything trains


def preflight(controller: Controller, obs: np.ndarray) -> None:
    """Call `controller` as the source bank will, on real observations `obs` of its env (N >= 2 rows,
    read-only), and refuse it in one line if it fails, returns what is not actions, acts differently
    when called again on the same observations, or acts on one row alone differently than within the
    batch: a source is a deterministic, stateless function of each observation (the bank calls it once
    per step for all envs, and again for the last states of episodes)."""
    obs = np.array(obs, dtype=np.float64 if obs.dtype.kind != "f" else obs.dtype)
    obs.flags.writeable = False
    batch = _watched(controller, obs)
    if not np.array_equal(batch, _watched(controller, obs), equal_nan=True):
        raise ControllerError(f"controller {controller.name} is not deterministic: two calls on the same "
                              f"{len(obs)} observations gave different actions (a source must be a function of "
                              f"the observation, without randomness or state)")
    for i in range(len(obs)):
        if not same_actions(controller, _watched(controller, obs[i:i + 1])[0], batch[i]):
            raise ControllerError(f"controller {controller.name} acts on observation {i} alone differently than "
                                  f"within a batch of {len(obs)}: act must map each row of its (N, "
                                  f"{controller.obs_dim}) input on its own")


def _watched(controller: Controller, obs: np.ndarray) -> np.ndarray:
    """`controller.actions(obs)`; a warning on this module's log names the controller if the call is
    still running after SLOW_SECONDS."""
    timer = threading.Timer(SLOW_SECONDS, log.warning, (
        "controller %s has not returned after %g s on %d observation(s) of the target env; still waiting "
        "(Ctrl-C stops)", controller.name, SLOW_SECONDS, len(obs)))
    timer.daemon = True
    timer.start()
    try:
        return controller.actions(obs)
    finally:
        timer.cancel()


def same_actions(controller: Controller, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two of `controller`'s outputs (`actions`) are the same actions: exactly for discrete ones;
    for box ones within 1e-4 of the action range, as float arithmetic (BLAS) rounds by the batch's shape
    and by the CPU."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        return False
    if controller.discrete:
        return bool(np.array_equal(a, b))
    return bool(np.allclose(a, b, rtol=1e-4, atol=1e-4 * float(np.max(controller._high - controller._low))))
