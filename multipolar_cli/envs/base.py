"""An environment family: the paper's parameter table as data, plus one function that applies it."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from multipolar_cli.errors import UserError, described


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
    """A family of environments: everything the tool needs, as data. The built-in families and the
    plugins (`multipolar_cli.envs`: entry points, MULTIPOLAR_ENV_PLUGINS) are the same kind of object."""

    name: str  # as instance files, zoo ids and run folders spell it: lowercase letters, digits, - and _
    env_id: str  # what gym.make builds, before `apply`
    params: tuple[Param, ...]
    apply: Apply  # the family's physics, named DEFAULT_PHYSICS
    algorithm: str  # "ppo" or "sac"
    preset: Mapping[str, Any]  # its hyperparameters (the paper's for the built-ins; reference-facts section 1)
    paper_table: str = ""  # where the paper lists the parameters, for the built-ins
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    notes: str = ""  # e.g. how a parameter reaches the simulator, or what the observations hold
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
            v = params[p.name]
            try:  # an int past float's range (JSON has no limit), a string, None: each a user's value
                value = math.nan if isinstance(v, (bool, np.bool_, str, bytes, bytearray)) else float(v)
            except (OverflowError, TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):
                raise UserError(f"{p.name}: value {described(v)} is not a finite number")
            check_value(p, value)

    def make(self, params: Mapping[str, float], physics: str = DEFAULT_PHYSICS, **kwargs: Any) -> gym.Env:
        """A new, independent env instance with these parameters applied (under `physics`)."""
        self.check_params(params)
        apply = self._apply(physics)
        try:
            env = gym.make(self.env_id, **{**self.make_kwargs, **kwargs})
        except Exception as e:  # noqa: BLE001 - a plugin's env id or its constructor: one line naming the family
            first = str(e).strip().splitlines()
            hint = " (register it with gymnasium.register in the family's module)" \
                if type(e).__name__ in ("NameNotFound", "NamespaceNotFound", "VersionNotFound") else ""
            raise UserError(f"env family {self.name}: gymnasium cannot make {self.env_id!r}: {type(e).__name__}"
                            f"{': ' + first[0][:200] if first else ''}{hint}") from None
        out = apply(env, {k: float(v) for k, v in params.items()})
        if not isinstance(out, gym.Env):
            env.close()
            raise UserError(f"env family {self.name}: its apply returned {'None' if out is None else described(out)}, not the gymnasium Env "
                            f"it was given")
        return out


def check_value(p: Param, value: float, what: str = "value") -> None:
    if not math.isfinite(value):
        raise UserError(f"{p.name}: {what} {value} is not a finite number")
    below = value < p.valid_low if p.valid_low_inclusive else value <= p.valid_low
    if below or value > p.valid_high:
        lo = "[" if p.valid_low_inclusive else "("
        raise UserError(f"{p.name}: {what} {value} is outside the admissible {lo}{p.valid_low}, {p.valid_high}]")


NAME_PATTERN = r"[a-z0-9][a-z0-9_-]{0,63}"  # a family's or physics' name: part of zoo ids and run folder names
PARAM_PATTERN = r"[A-Za-z_][A-Za-z0-9_]{0,63}"  # a parameter's: a JSON key and `--range name=low:high`
ALGORITHMS = ("ppo", "sac")


def validate_family(family: object, name: str | None = None) -> EnvFamily:
    """`family` if it is a well-formed EnvFamily (registered as `name`), else ValueError with one line.

    What can be checked without building an env or importing torch: the preset's own validation
    is `training.config.resolve`'s, and whether the parameters reach the dynamics is `envs.check`'s.
    """
    if not isinstance(family, EnvFamily):
        raise ValueError(f"is a {type(family).__name__}, not a multipolar_cli.envs.EnvFamily")
    f = family
    if not isinstance(f.name, str) or not re.fullmatch(NAME_PATTERN, f.name):
        raise ValueError(f"name {f.name!r} is not lowercase letters, digits, - and _ (at most 64)")
    if name is not None and f.name != name:
        raise ValueError(f"the family is named {f.name!r}, but registered as {name!r}")
    if not isinstance(f.env_id, str) or not f.env_id:
        raise ValueError(f"env_id {f.env_id!r} is not a gymnasium id")
    for what, fn in (("apply", f.apply), *((f"physics {v.name!r} apply", getattr(v, "apply", None))
                                           for v in f.physics_variants)):
        if not callable(fn):
            raise ValueError(f"{what} is not a function (env, params) -> env")
    if f.algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm {f.algorithm!r} is not one of {', '.join(ALGORITHMS)}")
    if not isinstance(f.preset, Mapping) or f.preset.get("algorithm") != f.algorithm:
        raise ValueError(f"preset must be a mapping whose algorithm is {f.algorithm!r}")
    if not isinstance(f.make_kwargs, Mapping):
        raise ValueError("make_kwargs must be a mapping")
    if not isinstance(f.params, (tuple, list)) or not f.params:
        raise ValueError("params must be a non-empty tuple of Param")
    seen: set[str] = set()
    for p in f.params:
        if not isinstance(p, Param):
            raise ValueError(f"params holds a {type(p).__name__}, not a Param")
        if not isinstance(p.name, str) or not re.fullmatch(PARAM_PATTERN, p.name):
            raise ValueError(f"parameter name {p.name!r} is not an identifier")
        if p.name in seen:
            raise ValueError(f"parameter {p.name!r} is listed twice")
        seen.add(p.name)
        numbers = {"low": p.low, "high": p.high, "valid_low": p.valid_low, "valid_high": p.valid_high,
                   **({} if p.default is None else {"default": p.default})}
        for key, value in numbers.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise ValueError(f"parameter {p.name}: {key} {value!r} is not a number")
        if not p.low <= p.high:
            raise ValueError(f"parameter {p.name}: low {p.low} exceeds high {p.high}")
        try:
            check_value(p, p.low, "low bound")
            check_value(p, p.high, "high bound")
            if p.default is not None:
                check_value(p, p.default, "default")
        except UserError as e:
            raise ValueError(f"parameter {e}") from None
    physics = [DEFAULT_PHYSICS]
    for v in f.physics_variants:
        if not isinstance(v, Physics) or not isinstance(v.name, str) or not re.fullmatch(NAME_PATTERN, v.name):
            raise ValueError(f"physics variant {getattr(v, 'name', v)!r} is not a Physics with a lowercase name")
        if v.name in physics:
            raise ValueError(f"physics {v.name!r} is listed twice (or is the default's name)")
        physics.append(v.name)
    return f
