"""An environment family: the paper's parameter table as data, plus one function that applies it."""

from __future__ import annotations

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


@dataclass(frozen=True)
class EnvFamily:
    name: str
    env_id: str
    paper_table: str
    params: tuple[Param, ...]
    # apply(env, params) -> env: sets the parameters on a freshly made env (may wrap it).
    apply: Callable[[gym.Env, Mapping[str, float]], gym.Env]
    algorithm: str  # "ppo" or "sac"
    preset: Mapping[str, Any]  # the paper's hyperparameters (reference-facts section 1)
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    notes: str = ""

    @property
    def param_names(self) -> list[str]:
        return [p.name for p in self.params]

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise UserError(f"{self.name} has no parameter {name!r} (known: {', '.join(self.param_names)})")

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

    def make(self, params: Mapping[str, float], **kwargs: Any) -> gym.Env:
        """A new, independent env instance with these parameters applied."""
        self.check_params(params)
        env = gym.make(self.env_id, **{**self.make_kwargs, **kwargs})
        return self.apply(env, {k: float(v) for k, v in params.items()})


def check_value(p: Param, value: float, what: str = "value") -> None:
    if not math.isfinite(value):
        raise UserError(f"{p.name}: {what} {value} is not a finite number")
    below = value < p.valid_low if p.valid_low_inclusive else value <= p.valid_low
    if below or value > p.valid_high:
        lo = "[" if p.valid_low_inclusive else "("
        raise UserError(f"{p.name}: {what} {value} is outside the admissible {lo}{p.valid_low}, {p.valid_high}]")
