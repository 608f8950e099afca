"""Environment instances: sampled parameter sets, stored as a versioned, validated JSON file."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from multipolar_cli import __version__
from multipolar_cli.envs import DEFAULT_PHYSICS, get_family
from multipolar_cli.envs.base import check_value
from multipolar_cli.errors import UserError
from multipolar_cli.fileio import atomic_write_text
from multipolar_cli.validation import one_line

FORMAT = "multipolar.instances"
FORMAT_VERSION = 1
MAX_INSTANCES = 100_000
MAX_FILE_BYTES = 64 << 20


# strict: `true` is not 1.0 and "1.5" is not a number; NaN and infinities are refused
STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class Range(BaseModel):
    model_config = STRICT
    low: float
    high: float


class Instance(BaseModel):
    model_config = STRICT
    id: int = Field(ge=0)
    params: dict[str, float]
    physics: str = DEFAULT_PHYSICS  # set from its file's `physics`; not written per instance

    def key(self, family: str) -> str:
        """Identity of the dynamics themselves, independent of file and id."""
        ident: dict = {"family": family, "params": self.params}
        if self.physics != DEFAULT_PHYSICS:  # keys of default-physics instances stay what they were
            ident["physics"] = self.physics
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


class InstanceSet(BaseModel):
    model_config = STRICT
    format: Literal["multipolar.instances"] = FORMAT
    version: Literal[1] = FORMAT_VERSION
    family: str
    physics: str = DEFAULT_PHYSICS  # how the parameters reach the simulator (`multipolar envs` lists them)
    seed: int = Field(ge=0, le=2**32 - 1)
    ranges: dict[str, Range]
    instances: list[Instance] = Field(min_length=1, max_length=MAX_INSTANCES)
    tool_version: str = __version__

    @model_validator(mode="after")
    def _consistent(self) -> InstanceSet:
        family = get_family(self.family)
        family.check_physics(self.physics)
        for inst in self.instances:
            if "physics" in inst.model_fields_set and inst.physics != self.physics:
                raise ValueError(f"instance {inst.id} has physics {inst.physics!r}, the file {self.physics!r}")
            inst.physics = self.physics
        if set(self.ranges) != set(family.param_names):
            raise ValueError(f"ranges must cover exactly {', '.join(family.param_names)}")
        ids = [i.id for i in self.instances]
        if len(set(ids)) != len(ids):
            raise ValueError("instance ids are not unique")
        for inst in self.instances:
            family.check_params(inst.params)
            for name, value in inst.params.items():
                r = self.ranges[name]
                if not r.low <= value <= r.high:
                    raise ValueError(f"instance {inst.id}: {name}={value} outside its range [{r.low}, {r.high}]")
        return self

    def get(self, instance_id: int) -> Instance:
        for inst in self.instances:
            if inst.id == instance_id:
                return inst
        ids = sorted(i.id for i in self.instances)
        raise UserError(f"no instance {instance_id} in this file (ids {ids[0]}..{ids[-1]})")


def parse_range(text: str) -> tuple[str, float, float]:
    """`name=low:high` -> (name, low, high)."""
    try:
        name, bounds = text.split("=", 1)
        low_s, high_s = bounds.split(":", 1)
        return name.strip(), float(low_s), float(high_s)
    except ValueError:
        raise UserError(f"invalid range {text!r}: expected name=low:high, e.g. length=0.5:1.5") from None


def sample(family_name: str, n: int, seed: int, overrides: Sequence[str] = (),
           physics: str = DEFAULT_PHYSICS) -> InstanceSet:
    """N instances drawn uniformly from the paper's ranges (or user overrides), reproducibly from `seed`.
    The physics does not change the draws: the same seed gives the same parameters under each."""
    family = get_family(family_name)
    family.check_physics(physics)
    if n <= 0:
        raise UserError(f"-n must be a positive number of instances, got {n}")
    if n > MAX_INSTANCES:
        raise UserError(f"-n {n}: at most {MAX_INSTANCES:,} instances in one file")
    ranges = family.default_ranges()
    for text in overrides:
        name, low, high = parse_range(text)
        p = family.param(name)
        check_value(p, low, "low bound")
        check_value(p, high, "high bound")
        if not low <= high:
            raise UserError(f"invalid range {text!r}: low bound must not exceed high bound")
        ranges[name] = (low, high)
    paper = family.default_ranges()
    given = [p.name for p in family.params if ranges[p.name] != paper[p.name]]
    from multipolar_cli.envs.check import is_plugin, probe_ranges

    # the family's own ranges are its author's to vouch for, a user's may reach where nothing can; a plugin's
    # family is probed at least at its middle (an env id gymnasium does not know, an `apply` that fails)
    if given or is_plugin(family):
        probe_ranges(family, ranges, given, physics)
    rng = np.random.default_rng(seed)
    # One column per parameter, in table order: adding instances (larger n) keeps the first ones.
    draws = rng.uniform(size=(n, len(family.params)))
    instances = []
    for i in range(n):
        params = {}
        for j, p in enumerate(family.params):
            low, high = ranges[p.name]
            params[p.name] = float(low + (high - low) * draws[i, j])
        instances.append(Instance(id=i, params=params))
    return InstanceSet(
        family=family.name,
        physics=physics,
        seed=seed,
        ranges={k: Range(low=lo, high=hi) for k, (lo, hi) in ranges.items()},
        instances=instances,
    )


def write(instances: InstanceSet, path: str | Path) -> Path:
    text = instances.model_dump_json(indent=2, exclude={"instances": {"__all__": {"physics"}}}) + "\n"
    # Round-trip through the validator before anything touches the disk.
    InstanceSet.model_validate_json(text)
    return atomic_write_text(path, text)


def read(path: str | Path) -> InstanceSet:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"instances file {path} does not exist")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise UserError(f"instances file {path} is larger than {MAX_FILE_BYTES >> 20} MB")
    try:
        return InstanceSet.model_validate_json(path.read_bytes())
    except ValidationError as e:
        raise UserError(f"instances file {path} is invalid: {one_line(e)}") from None
    except UserError as e:
        raise UserError(f"instances file {path} is invalid: {e}") from None


def same_dynamics(a: Mapping[str, float], b: Mapping[str, float], physics_a: str = DEFAULT_PHYSICS,
                  physics_b: str = DEFAULT_PHYSICS) -> bool:
    return physics_a == physics_b and a.keys() == b.keys() and \
        all(math.isclose(a[k], b[k], rel_tol=0, abs_tol=1e-12) for k in a)
