"""An environment family: the paper's parameter table as data, plus one function that applies it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from multipolar_cli.errors import UserError


@dataclass(frozen=True)
class Param:
    """One sampled dynamics/kinematics factor: uniform in [low, high] unless the user overrides it."""

    name: str
    low: float
    high: float
    doc: str
    # Physically admissible bounds for user-given ranges (a negative mass is an error, not a range).
    valid_low: float = 0.0
    valid_high: float = math.inf
    valid_low_inclusive: bool = False
    default: float | None = None  # the stock env's value (`--default-instance`), if it has one


def with_defaults(params: tuple[Param, ...], **defaults: float) -> tuple[Param, ...]:
    """The table with each named parameter's stock value filled in."""
    unknown = set(defaults) - {p.name for p in params}
    if unknown:
        raise ValueError(f"defaults for unknown parameters {sorted(unknown)}")
    return tuple(dataclasses.replace(p, default=defaults.get(p.name, p.default)) for p in params)


Apply = Callable[[gym.Env, Mapping[str, float]], gym.Env]  # sets the parameters on a fresh env (may wrap it)

DEFAULT_PHYSICS = "correct"


@dataclass(frozen=True)
class Physics:
    """Another way of applying the same parameter table, e.g. to reproduce a published code's bug."""

    name: str
    apply: Apply
    doc: str


@dataclass(frozen=True)
class EnvFamily:
    name: str
    env_id: str
    paper_table: str
    params: tuple[Param, ...]
    apply: Apply  # the family's physics, named DEFAULT_PHYSICS
    algorithm: str  # "ppo" or "sac"
    preset: Mapping[str, Any]  # the paper's hyperparameters (reference-facts section 1)
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    notes: str = ""
    physics_variants: tuple[Physics, ...] = ()  # besides DEFAULT_PHYSICS

    @property
    def physics_names(self) -> list[str]:
        return [DEFAULT_PHYSICS, *(v.name for v in self.physics_variants)]

    def check_physics(self, physics: str) -> None:
        if physics not in self.physics_names:
            raise UserError(f"{self.name} has no physics {physics!r} (known: {', '.join(self.physics_names)})")

    def _apply(self, physics: str) -> Apply:
        self.check_physics(physics)
        return next((v.apply for v in self.physics_variants if v.name == physics), self.apply)

    @property
    def param_names(self) -> list[str]:
        return [p.name for p in self.params]

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise UserError(f"{self.name} has no parameter {name!r} (known: {', '.join(self.param_names)})")

    def default_params(self) -> dict[str, float] | None:
        """The stock env's parameters, or None if a parameter has no stock value."""
        if any(p.default is None for p in self.params):
            return None
        return {p.name: float(p.default) for p in self.params}

    def default_ranges(self) -> dict[str, tuple[float, float]]:
        return {p.name: (p.low, p.high) for p in self.params}

    def check_params(self, params: Mapping[str, float]) -> None:
        missing = set(self.param_names) - set(params)
        extra = set(params) - set(self.param_names)
        if missing or extra:
            raise UserError(
                f"{self.name} parameters must be exactly {', '.join(self.param_names)}"
                + (f"; missing {', '.join(sorted(missing))}" if missing else "")
                + (f"; unknown {', '.join(sorted(extra))}" if extra else "")
            )
        for p in self.params:
            check_value(p, float(params[p.name]))

    def make(self, params: Mapping[str, float], physics: str = DEFAULT_PHYSICS, **kwargs: Any) -> gym.Env:
        """A new, independent env instance with these parameters applied (under `physics`)."""
        self.check_params(params)
        apply = self._apply(physics)
        env = gym.make(self.env_id, **{**self.make_kwargs, **kwargs})
        return apply(env, {k: float(v) for k, v in params.items()})


def check_value(p: Param, value: float, what: str = "value") -> None:
    if not math.isfinite(value):
        raise UserError(f"{p.name}: {what} {value} is not a finite number")
    below = value < p.valid_low if p.valid_low_inclusive else value <= p.valid_low
    if below or value > p.valid_high:
        lo = "[" if p.valid_low_inclusive else "("
        raise UserError(f"{p.name}: {what} {value} is outside the admissible {lo}{p.valid_low}, {p.valid_high}]")
