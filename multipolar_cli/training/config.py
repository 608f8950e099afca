"""Training hyperparameters: the paper's presets, overridable by YAML files and `--set key=value`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import torch as th
import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveInt, ValidationError, field_validator, model_validator
from stable_baselines3.common.utils import LinearSchedule

from multipolar_cli.envs.base import EnvFamily
from multipolar_cli.errors import UserError
from multipolar_cli.validation import one_line

Schedule = float | str  # a constant, or "lin_<start>" for a linear decay to 0 (as in rl-baselines-zoo)

ACTIVATIONS = {"tanh": th.nn.Tanh, "relu": th.nn.ReLU}


def _check_schedule(v: Schedule) -> Schedule:
    start = v
    if isinstance(v, str):
        try:
            if not v.startswith("lin_"):
                raise ValueError
            start = float(v[4:])
        except ValueError:
            raise ValueError(f"schedule {v!r} must be a number or 'lin_<start>'") from None
    if not start > 0:
        raise ValueError("must be positive")
    return v


def schedule(v: Schedule):
    if isinstance(v, str):
        return LinearSchedule(float(v[4:]), 0.0, 1.0)
    return float(v)


class _Common(BaseModel):
    model_config = ConfigDict(extra="forbid")
    timesteps: int = Field(gt=0)
    n_envs: int = Field(gt=0)
    gamma: float = Field(gt=0, le=1)
    learning_rate: Schedule
    net_arch: list[PositiveInt]
    activation: Literal["tanh", "relu"]
    normalize_obs: bool
    normalize_reward: bool

    _lr = field_validator("learning_rate")(_check_schedule)


class PPOConfig(_Common):
    algorithm: Literal["ppo"] = "ppo"
    n_steps: int = Field(gt=0)
    batch_size: int = Field(gt=0)
    n_epochs: int = Field(gt=0)
    gae_lambda: float = Field(ge=0, le=1)
    clip_range: Schedule
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5

    _clip = field_validator("clip_range")(_check_schedule)

    @model_validator(mode="after")
    def _rollout(self) -> PPOConfig:
        # SB3 normalises advantages per minibatch: it needs at least two samples in each
        if self.batch_size < 2 or self.n_steps * self.n_envs < 2:
            raise ValueError("batch_size and n_steps * n_envs must be at least 2")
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
            ent_coef=self.ent_coef,
            vf_coef=self.vf_coef,
            max_grad_norm=self.max_grad_norm,
        )


class SACConfig(_Common):
    algorithm: Literal["sac"] = "sac"
    batch_size: int = Field(gt=0)
    buffer_size: int = Field(gt=0)
    learning_starts: int = Field(ge=0)
    tau: float = Field(gt=0, le=1)
    train_freq: int = Field(gt=0)
    gradient_steps: int = Field(gt=0)
    ent_coef: float | Literal["auto"] = "auto"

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


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """`key=value` pairs; values are read as YAML scalars/lists (`net_arch=[32,32]`, `gamma=0.95`)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"invalid --set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError:
            raise UserError(f"invalid --set {item!r}: value is not valid YAML") from None
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise UserError(f"config file {path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserError(f"config file {path} must hold a mapping of hyperparameters")
    return data


def resolve(
    family: EnvFamily,
    overrides: Mapping[str, Any] | None = None,
    timesteps: int | None = None,
) -> TrainConfig:
    """The family's paper preset, updated by `overrides`, then by an explicit timestep budget."""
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
