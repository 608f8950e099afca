"""Training hyperparameters: the paper's presets, overridable by YAML files and `--set key=value`."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import torch as th
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from stable_baselines3.common.utils import LinearSchedule

from multipolar_cli.envs.base import EnvFamily
from multipolar_cli.errors import UserError
from multipolar_cli.validation import one_line

Schedule = float | str  # a constant, or "lin_<start>" for a linear decay to 0 (as in rl-baselines-zoo)

ACTIVATIONS = {"tanh": th.nn.Tanh, "relu": th.nn.ReLU}

# Admissible bounds: what a user could sensibly mean, and what fits in memory and time here. Past
# them a value is refused before anything trains (a run that diverges inside them is stopped).
MAX_TIMESTEPS = 10**9  # ~6 days of CartPole on one core
MAX_ENVS = 256
MAX_ROLLOUT = 2**20  # n_steps * n_envs transitions held in memory per update
MAX_UNITS, MAX_LAYERS = 4096, 16
MAX_BUFFER = 10**7  # SAC replay transitions (~1 GB for LunarLander)


def _check_schedule(v: Schedule, high: float) -> Schedule:
    start = v
    if isinstance(v, str):
        try:
            if not v.startswith("lin_"):
                raise ValueError
            start = float(v[4:])
        except ValueError:
            raise ValueError(f"schedule {v!r} must be a number or 'lin_<start>'") from None
    if not (math.isfinite(start) and 0 < start <= high):
        raise ValueError(f"must be positive and at most {high:g}, got {start}")
    return v


def _bounded_schedule(high: float):
    return lambda v: _check_schedule(v, high)


def schedule(v: Schedule):
    if isinstance(v, str):
        return LinearSchedule(float(v[4:]), 0.0, 1.0)
    return float(v)


class _Common(BaseModel):
    # New optional hyperparameters default to None: a run's identity (its name) leaves None out,
    # so adding one does not rename the runs made before it (training.jobs.run_name).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    timesteps: int = Field(gt=0, le=MAX_TIMESTEPS)
    n_envs: int = Field(gt=0, le=MAX_ENVS)
    gamma: float = Field(gt=0, le=1)
    learning_rate: Schedule
    net_arch: list[Annotated[int, Field(gt=0, le=MAX_UNITS)]] = Field(max_length=MAX_LAYERS)
    activation: Literal["tanh", "relu"]
    normalize_obs: bool
    normalize_reward: bool

    _lr = field_validator("learning_rate")(_bounded_schedule(1.0))


class PPOConfig(_Common):
    algorithm: Literal["ppo"] = "ppo"
    n_steps: int = Field(gt=0, le=MAX_ROLLOUT)
    batch_size: int = Field(gt=0, le=MAX_ROLLOUT)
    n_epochs: int = Field(gt=0, le=1000)
    gae_lambda: float = Field(ge=0, le=1)
    clip_range: Schedule
    ent_coef: float = Field(0.0, ge=0, le=10)
    vf_coef: float = Field(0.5, ge=0, le=100)
    max_grad_norm: float = Field(0.5, gt=0, le=1e6)
    # None: SB3's default, no value clipping; a number or lin_ schedule clips V around its old value
    clip_range_vf: Schedule | None = None
    # "sb3": SB3's MSE of the (clipped) value; "ppo2": stable-baselines 2's 0.5 * max(unclipped, clipped)
    value_loss: Literal["sb3", "ppo2"] = "sb3"

    _clip = field_validator("clip_range")(_bounded_schedule(1.0))

    @field_validator("clip_range_vf")
    @classmethod
    def _clip_vf(cls, v: Schedule | None) -> Schedule | None:
        return None if v is None else _check_schedule(v, 1e6)

    @model_validator(mode="after")
    def _rollout(self) -> PPOConfig:
        # SB3 normalises advantages per minibatch: it needs at least two samples in each
        if self.batch_size < 2 or self.n_steps * self.n_envs < 2:
            raise ValueError("batch_size and n_steps * n_envs must be at least 2")
        if self.n_steps * self.n_envs > MAX_ROLLOUT:
            raise ValueError(f"n_steps * n_envs is {self.n_steps * self.n_envs:,}, at most {MAX_ROLLOUT:,} fit")
        return self

    def sb3_kwargs(self) -> dict[str, Any]:
        return dict(
            n_steps=self.n_steps,
            batch_size=self.batch_size,
            n_epochs=self.n_epochs,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            learning_rate=schedule(self.learning_rate),
            clip_range=schedule(self.clip_range),
            clip_range_vf=None if self.clip_range_vf is None else schedule(self.clip_range_vf),
            value_loss=self.value_loss,
            ent_coef=self.ent_coef,
            vf_coef=self.vf_coef,
            max_grad_norm=self.max_grad_norm,
        )


class SACConfig(_Common):
    algorithm: Literal["sac"] = "sac"
    batch_size: int = Field(gt=0, le=65536)
    buffer_size: int = Field(gt=0, le=MAX_BUFFER)
    learning_starts: int = Field(ge=0, le=MAX_TIMESTEPS)
    tau: float = Field(gt=0, le=1)
    train_freq: int = Field(gt=0, le=10**6)
    gradient_steps: int = Field(gt=0, le=1000)
    ent_coef: Annotated[float, Field(gt=0, le=10)] | Literal["auto"] = "auto"

    def sb3_kwargs(self) -> dict[str, Any]:
        return dict(
            batch_size=self.batch_size,
            buffer_size=self.buffer_size,
            learning_starts=self.learning_starts,
            tau=self.tau,
            gamma=self.gamma,
            train_freq=self.train_freq,
            gradient_steps=self.gradient_steps,
            ent_coef=self.ent_coef,
            learning_rate=schedule(self.learning_rate),
        )


TrainConfig = PPOConfig | SACConfig


# YAML 1.1 reads `1e-3` (no dot) and `1E5` as strings; a user means numbers
_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _numbers(value: Any) -> Any:
    """Plain numbers in every usual spelling as numbers (ints stay ints), inside lists too."""
    if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
        x = float(value)
        return int(x) if x.is_integer() and re.fullmatch(r"[-+]?\d+", value.strip()) else x
    if isinstance(value, list):
        return [_numbers(v) for v in value]
    return value


MAX_YAML_DEPTH = 64  # a hyperparameter file needs 2 or 3 levels


class _Refused(yaml.YAMLError):
    """Valid YAML that config input may not use; its message follows "config file X" or "value"."""


class _ConfigLoader(yaml.SafeLoader):
    """yaml.safe_load without anchors and aliases, and with nesting bounded. Aliases share nodes, but
    `_numbers` copies them, so a few hundred bytes of them expand to billions of values; composing
    recurses, so deep nesting would end in a RecursionError."""

    _depth = 0

    def compose_node(self, parent, index):
        event = self.peek_event()
        where = f"line {event.start_mark.line + 1}"
        if event.anchor is not None:  # an alias event has the anchor it refers to
            what = "alias (*" if isinstance(event, yaml.AliasEvent) else "anchor (&"
            raise _Refused(f"uses a YAML {what}{event.anchor}, {where}): anchors and aliases are not supported")
        if self._depth >= MAX_YAML_DEPTH:
            raise _Refused(f"nests deeper than {MAX_YAML_DEPTH} levels ({where})")
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node):
        try:
            return super().construct_yaml_int(node)
        except ValueError:  # past Python's limit on the digits int(str) reads (4300)
            raise _Refused(f"has an integer with too many digits (line {node.start_mark.line + 1})") from None


_ConfigLoader.add_constructor("tag:yaml.org,2002:int", _ConfigLoader.construct_yaml_int)


def _safe_load(text: str) -> Any:
    return yaml.load(text, Loader=_ConfigLoader)  # noqa: S506 - a SafeLoader subclass


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """`key=value` pairs; values are read as YAML scalars/lists (`net_arch=[32,32]`, `gamma=0.95`, `1e-3`)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"invalid --set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = _numbers(_safe_load(value))
        except _Refused as e:
            raise UserError(f"invalid --set {item!r}: value {e}") from None
        except yaml.YAMLError:
            raise UserError(f"invalid --set {item!r}: value is not valid YAML") from None
    return out


MAX_CONFIG_BYTES = 1 << 20


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"config file {path} does not exist")
    if path.stat().st_size > MAX_CONFIG_BYTES:
        raise UserError(f"config file {path} is larger than {MAX_CONFIG_BYTES >> 20} MB: not a hyperparameter file")
    try:
        data = _safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"config file {path} is not UTF-8 text") from None
    except _Refused as e:
        raise UserError(f"config file {path} {e}") from None
    except yaml.YAMLError as e:
        raise UserError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise UserError(f"config file {path} must hold a mapping of hyperparameter names to values")
    return {k: _numbers(v) for k, v in data.items()}


def check_preset(family: EnvFamily) -> TrainConfig:
    """The family's own preset, validated alone: one that fails is the family's fault, so the error
    names where the family came from (a plugin's package), not the user's overrides."""
    model = PPOConfig if family.algorithm == "ppo" else SACConfig
    try:
        return model.model_validate(dict(family.preset))
    except ValidationError as e:
        from multipolar_cli.envs import FAMILIES

        raise UserError(f"{FAMILIES.describe(family.name)} has an invalid preset: {one_line(e)}") from None


def resolve(
    family: EnvFamily,
    overrides: Mapping[str, Any] | None = None,
    timesteps: int | None = None,
) -> TrainConfig:
    """The family's paper preset, updated by `overrides`, then by an explicit timestep budget."""
    check_preset(family)
    data = {**family.preset, **(overrides or {})}
    if timesteps is not None:
        data["timesteps"] = timesteps
    if data.get("algorithm") != family.algorithm:
        raise UserError(f"{family.name} is trained with {family.algorithm}; algorithm cannot be changed")
    model = PPOConfig if family.algorithm == "ppo" else SACConfig
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise UserError(f"invalid hyperparameters: {one_line(e)}") from None
