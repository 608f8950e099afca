"""The zoo: frozen source policies as self-describing safetensors files.

A file holds the deterministic actor's layers (`layers.<l>.weight/bias`), optionally its own
observation statistics (`obs_norm.mean/var`), and JSON metadata validated by `SourceMeta`.
Loading parses a header and raw arrays only: no pickle, no `torch.load`, no code from the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from safetensors import safe_open
from safetensors.numpy import save_file

from multipolar_cli import __version__
from multipolar_cli.envs.base import DEFAULT_PHYSICS
from multipolar_cli.errors import UserError, not_a_file
from multipolar_cli.fileio import atomic_write
from multipolar_cli.zoo.controllers import PREFLIGHT_ROWS, Controller, preflight
from multipolar_cli.zoo.sources import SourceActor
from multipolar_cli.validation import one_line

FORMAT = "multipolar.source"
FORMAT_VERSION = 2  # 2: the content hash covers every metadata field (1 covered only the actions' fields)
META_KEY = "multipolar"
# a zoo file's metadata is a few KB: bounded before it is parsed, so no field of it (the layer sizes, the
# spaces) can cost memory or time out of proportion to the file's weights
MAX_META_BYTES = 1 << 20
ID_PATTERN = r"^[a-z0-9][a-z0-9_.-]{0,127}$"
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)  # a NaN or inf in a zoo header is refused


class InstanceRef(BaseModel):
    model_config = STRICT
    id: int
    params: dict[str, float]
    key: str  # hash of family + params (+ physics): the dynamics' identity, whatever file they came from
    file: str | None = None  # name of the instances file it was sampled into
    physics: str = DEFAULT_PHYSICS


class Architecture(BaseModel):
    model_config = STRICT
    hidden: list[int]
    activation: Literal["tanh", "relu"]
    output: Literal["argmax", "clip", "tanh"]


class ObsNorm(BaseModel):
    model_config = STRICT
    enabled: bool
    clip: float = Field(gt=0)
    epsilon: float = Field(gt=0)


class SpaceSpec(BaseModel):
    """Enough of a gymnasium space to decide whether a source fits a target."""

    model_config = STRICT
    kind: Literal["box", "discrete"]
    shape: list[int]
    n: int | None = None
    low: list[float] | None = None  # box actions only (observations may be unbounded)
    high: list[float] | None = None

    @classmethod
    def of(cls, space: spaces.Space, bounds: bool) -> SpaceSpec:
        if isinstance(space, spaces.Discrete):
            return cls(kind="discrete", shape=[], n=int(space.n))
        if isinstance(space, spaces.Box):
            if bounds:
                return cls(kind="box", shape=list(space.shape), low=space.low.tolist(), high=space.high.tolist())
            return cls(kind="box", shape=list(space.shape))
        raise UserError(f"unsupported space {space}")


def _finite(value: Any, where: str) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where}: {value} is not a finite number")
    if isinstance(value, dict):
        for k, v in value.items():
            _finite(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _finite(v, f"{where}[{i}]")


class SourceMeta(BaseModel):
    model_config = STRICT
    format: Literal["multipolar.source"] = FORMAT
    format_version: Literal[2] = FORMAT_VERSION
    id: str = Field(pattern=ID_PATTERN)
    family: str
    env_id: str = Field(pattern=r"^[\w./:-]{1,200}$")  # gymnasium's id characters: it is shown and put in model cards
    instance: InstanceRef
    # how it was made: trained by this tool (ppo, sac), imported from Stable-Baselines3 (any of its
    # algorithms), or "handmade", a controller written as an MLP
    algorithm: Literal["ppo", "sac", "a2c", "td3", "dqn", "handmade"]
    hyperparameters: dict[str, Any]
    seed: int
    timesteps: int = Field(ge=0)  # training steps (0 for a hand-made controller)
    # mean of the last 100 training episodes (paper, Figure 4); None if none ended. Bounded: 1.7e308 is a
    # finite float that no table or histogram can show
    final_return: float | None = Field(ge=-1e15, le=1e15)
    n_train_episodes: int = Field(ge=0)
    architecture: Architecture
    obs_norm: ObsNorm
    observation_space: SpaceSpec
    action_space: SpaceSpec
    tool_version: str
    created: datetime
    provenance: dict[str, Any] = Field(default_factory=dict)  # e.g. the SB3 zip or Hub commit it came from
    content_hash: str = Field(pattern=r"^sha256:[0-9a-f]{64}$")

    @field_validator("hyperparameters", "provenance")
    @classmethod
    def _no_nan(cls, v: dict[str, Any], info) -> dict[str, Any]:
        _finite(v, info.field_name)
        return v


@dataclass(frozen=True)
class ZooEntry:
    meta: SourceMeta
    actor: SourceActor
    path: Path


V1_FIELDS = ("architecture", "obs_norm", "observation_space", "action_space")  # what format 1 hashed


def content_hash(tensors: dict[str, np.ndarray], meta: SourceMeta | dict[str, Any], fields: Sequence[str] | None = None
                 ) -> str:
    """sha256 over the arrays and every metadata field but the hash itself (`fields`: only those, as
    format 1 did): editing any of them, e.g. `final_return` or the instance's parameters, is detected."""
    data = meta.model_dump(mode="json") if isinstance(meta, SourceMeta) else dict(meta)
    return tensors_hash(tensors, {k: v for k, v in data.items() if fields is None or k in fields})


def tensors_hash(tensors: dict[str, Any], meta: dict[str, Any]) -> str:
    """sha256 over a JSON header (its `content_hash` left out) and named arrays (numpy or torch)."""
    h = hashlib.sha256()
    h.update(json.dumps({k: v for k, v in meta.items() if k != "content_hash"}, sort_keys=True).encode())
    for name in sorted(tensors):
        t = tensors[name]
        t = np.ascontiguousarray(t.numpy() if hasattr(t, "numpy") else t)
        h.update(f"{name}|{t.dtype.str}|{t.shape}|".encode())
        h.update(t.tobytes())
    return "sha256:" + h.hexdigest()


def actor_tensors(actor: SourceActor) -> dict[str, np.ndarray]:
    tensors: dict[str, np.ndarray] = {}
    for l, (w, b) in enumerate(zip(actor.weights, actor.biases)):
        tensors[f"layers.{l}.weight"] = np.ascontiguousarray(w, dtype=np.float32)
        tensors[f"layers.{l}.bias"] = np.ascontiguousarray(b, dtype=np.float32)
    if actor.obs_mean is not None:
        tensors["obs_norm.mean"] = np.ascontiguousarray(actor.obs_mean, dtype=np.float64)
        tensors["obs_norm.var"] = np.ascontiguousarray(actor.obs_var, dtype=np.float64)
    return tensors


def complete_meta(actor: SourceActor, meta: dict[str, Any]) -> SourceMeta:
    """The validated, hashed metadata of `actor` from the fields its maker knows (training or import):
    architecture, normalisation, format and tool version are filled in from the actor itself."""
    full = {
        **meta,
        "architecture": {"hidden": actor.hidden, "activation": actor.activation, "output": actor.output},
        "obs_norm": {"enabled": actor.obs_mean is not None, "clip": actor.obs_clip, "epsilon": actor.obs_epsilon},
        "tool_version": __version__,
        "created": meta.get("created") or datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "content_hash": "sha256:" + "0" * 64,
    }
    try:
        validated = SourceMeta.model_validate(full)
    except ValidationError as e:
        raise ValueError(f"metadata fails validation: {one_line(e)}") from None
    return validated.model_copy(update={"content_hash": content_hash(actor_tensors(actor), validated)})


def save_source(zoo_dir: str | Path, actor: SourceActor, meta: dict[str, Any], overwrite: bool = False) -> Path:
    """Validate, hash and write a zoo entry atomically as `<zoo_dir>/<id>.safetensors`."""
    validated = complete_meta(actor, meta)
    path = Path(zoo_dir) / f"{validated.id}.safetensors"
    if path.exists() and not overwrite:
        raise UserError(f"zoo entry {validated.id} already exists in {zoo_dir} (pass --overwrite to replace it)")
    header = {META_KEY: validated.model_dump_json()}
    atomic_write(path, lambda p: save_file(actor_tensors(actor), str(p), metadata=header))
    return path


def _read(path: Path) -> tuple[SourceMeta, dict[str, np.ndarray] | None]:
    name = path.stem
    try:
        with safe_open(str(path), framework="np") as f:
            header = f.metadata() or {}
            if META_KEY not in header:
                raise UserError(f"zoo entry {name}: no multipolar metadata in {path}")
            if len(header[META_KEY]) > MAX_META_BYTES:
                raise UserError(f"zoo entry {name}: its metadata has {len(header[META_KEY]):,} characters, more than "
                                f"the {MAX_META_BYTES:,} a zoo file's may have")
            try:
                version = json.loads(header[META_KEY]).get("format_version")
            except (ValueError, AttributeError):
                version = None
            if version == 1:
                raise UserError(f"zoo entry {name}: {path} is in format 1 (multipolar 0.1), whose hash does not "
                                f"cover its metadata; `multipolar upgrade` re-hashes files you trust")
            try:
                meta = SourceMeta.model_validate_json(header[META_KEY])
            except ValidationError as e:
                raise UserError(f"zoo entry {name}: metadata fails validation: {one_line(e)}") from None
            return meta, {k: f.get_tensor(k) for k in f.keys()}
    except UserError:
        raise
    except Exception as e:  # safetensors reports truncation/corruption as SafetensorError or OSError
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"zoo entry {name}: {path} is not a readable safetensors file ({first})") from None


def load_source(path: str | Path, expected_id: str | None = None) -> ZooEntry:
    """Read and fully check a zoo file; its id must be its file name (or `expected_id`)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"zoo entry {path.stem}: {path} {not_a_file(path)}")
    meta, tensors = _read(path)
    if content_hash(tensors, meta) != meta.content_hash:
        raise UserError(f"zoo entry {meta.id}: content hash mismatch, the file is corrupt")
    if meta.id != (expected_id or path.stem):
        raise UserError(f"zoo entry {path.stem}: file name does not match its id {meta.id!r}")
    arch = meta.architecture
    n_layers = len(arch.hidden) + 1
    if 2 * n_layers > len(tensors) + 2:  # (each layer is two tensors; the statistics two more)
        raise UserError(f"zoo entry {meta.id}: its metadata lists {n_layers} layers, its file holds {len(tensors)} tensors")
    expected = {f"layers.{l}.{p}" for l in range(n_layers) for p in ("weight", "bias")}
    if meta.obs_norm.enabled:
        expected |= {"obs_norm.mean", "obs_norm.var"}
    if set(tensors) != expected:
        raise UserError(f"zoo entry {meta.id}: tensors {sorted(tensors)} do not match its architecture")
    act = meta.action_space
    try:
        actor = SourceActor(
            weights=[tensors[f"layers.{l}.weight"] for l in range(n_layers)],
            biases=[tensors[f"layers.{l}.bias"] for l in range(n_layers)],
            activation=arch.activation,
            output=arch.output,
            obs_mean=tensors.get("obs_norm.mean"),
            obs_var=tensors.get("obs_norm.var"),
            obs_clip=meta.obs_norm.clip,
            obs_epsilon=meta.obs_norm.epsilon,
            action_low=None if act.low is None else np.asarray(act.low, dtype=np.float32),
            action_high=None if act.high is None else np.asarray(act.high, dtype=np.float32),
        )
    except ValueError as e:
        raise UserError(f"zoo entry {meta.id}: {e}") from None
    if actor.hidden != arch.hidden:
        raise UserError(f"zoo entry {meta.id}: layer sizes {actor.hidden} differ from metadata {arch.hidden}")
    if [actor.obs_dim] != meta.observation_space.shape:
        raise UserError(f"zoo entry {meta.id}: first layer takes {actor.obs_dim} inputs, metadata says {meta.observation_space.shape}")
    d = act.n if act.kind == "discrete" else int(np.prod(act.shape))
    if actor.action_dim != d:
        raise UserError(f"zoo entry {meta.id}: last layer gives {actor.action_dim} outputs for an action space of {d}")
    if (act.kind == "discrete") != (arch.output == "argmax"):
        raise UserError(f"zoo entry {meta.id}: output rule {arch.output} does not fit a {act.kind} action space")
    return ZooEntry(meta=meta, actor=actor, path=path)


def needs_upgrade(path: Path) -> str | None:
    """"source" for a format-1 zoo file, "target" for a format-1 run policy, else None."""
    try:
        with safe_open(str(path), framework="np") as f:
            meta = json.loads((f.metadata() or {}).get(META_KEY, "{}"))
    except Exception:  # noqa: BLE001 - not ours to upgrade
        return None
    if not isinstance(meta, dict) or meta.get("format_version") != 1:
        return None
    return {"multipolar.source": "source", "multipolar.target": "target"}.get(meta.get("format"))


def upgrade_v1(path: str | Path) -> Path:
    """Rewrite a format-1 zoo file as format 2 in place (atomically): its v1 hash, over the arrays and
    the fields that change actions, must match; the rest of its metadata is taken on trust, which is
    why only the user can ask for this (`multipolar upgrade`)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"zoo entry {path.stem}: {path} {not_a_file(path)}")
    try:
        with safe_open(str(path), framework="np") as f:
            raw = json.loads((f.metadata() or {})[META_KEY])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same problem for the user
        raise UserError(f"zoo entry {path.stem}: {path} is not a readable zoo file ({type(e).__name__})") from None
    if not isinstance(raw, dict) or raw.get("format_version") != 1:
        raise UserError(f"zoo entry {path.stem}: {path} is not in format 1")
    if content_hash(tensors, raw, V1_FIELDS) != raw.get("content_hash"):
        raise UserError(f"zoo entry {path.stem}: content hash mismatch, the file is corrupt")
    meta = {**raw, "format_version": FORMAT_VERSION, "content_hash": "sha256:" + "0" * 64}
    try:
        validated = SourceMeta.model_validate(meta)
    except ValidationError as e:
        raise UserError(f"zoo entry {path.stem}: metadata fails validation: {one_line(e)}") from None
    validated = validated.model_copy(update={"content_hash": content_hash(tensors, validated)})
    atomic_write(path, lambda p: save_file(tensors, str(p), metadata={META_KEY: validated.model_dump_json()}))
    load_source(path)
    return path


def env_spaces(family: Any, params: dict[str, float], physics: str = DEFAULT_PHYSICS) -> tuple[SpaceSpec, SpaceSpec]:
    """The observation space (shape) and action space (with bounds) of `family` at `params`."""
    env = family.make(params, physics)
    try:
        return SpaceSpec.of(env.observation_space, bounds=False), SpaceSpec.of(env.action_space, bounds=True)
    finally:
        env.close()


def check_fits(family: Any, params: dict[str, float], entries: Sequence[ZooEntry],
               physics: str = DEFAULT_PHYSICS) -> None:
    """Refuse a source of another family, or one whose spaces are not the env's, before it acts; and
    a Python controller that does not act on the env's real observations as a source must
    (`controllers.preflight`)."""
    obs_spec, act_spec = env_spaces(family, params, physics)
    for e in entries:
        m = e.meta
        if m.family != family.name:
            raise UserError(f"source {m.id} is from env {m.family}, the target is {family.name}")
        if m.observation_space != obs_spec:
            raise UserError(f"source {m.id} observes {m.observation_space.shape}, the env gives {obs_spec.shape}")
        if m.action_space != act_spec:
            raise UserError(f"source {m.id} acts in {_space_text(m.action_space)}, the env takes {_space_text(act_spec)}")
    code = [e.actor for e in entries if isinstance(e.actor, Controller)]
    if code:
        obs = preflight_observations(family, params, physics)
        for controller in code:
            preflight(controller, obs)


def preflight_observations(family: Any, params: dict[str, float], physics: str = DEFAULT_PHYSICS) -> np.ndarray:
    """The observations controllers are tried on (`check_fits`) and a run records their actions on:
    this env's reset state and states under seeded random actions, read-only."""
    from multipolar_cli.envs.check import observation_batch

    env = family.make(params, physics)
    try:
        obs = observation_batch(env, PREFLIGHT_ROWS)
    except Exception as e:  # noqa: BLE001 - the simulator's own refusal (a probe names where, elsewhere)
        raise UserError(f"{family.name}: the simulation fails ({type(e).__name__}) while collecting the "
                        f"observations to try controllers on") from None
    finally:
        env.close()
    obs.flags.writeable = False
    return obs


def _space_text(s: SpaceSpec) -> str:
    return f"Discrete({s.n})" if s.kind == "discrete" else f"Box{tuple(s.shape)} [{s.low}, {s.high}]"


def shipped_zoo() -> Path:
    """The zoo shipped with the tool: inside an installed wheel, or the repository's `zoo/`."""
    env = os.environ.get("MULTIPOLAR_ZOO")
    if env:
        return Path(env)
    packaged = resources.files("multipolar_cli") / "_zoo"
    if packaged.is_dir():
        return Path(str(packaged))
    return Path(__file__).resolve().parents[2] / "zoo"


class Zoo:
    """A directory of `<id>.safetensors` entries."""

    def __init__(self, root: str | Path | None = None):
        # absolute: a run folder records it, and must find its sources from any working directory
        self.root = Path(root).absolute() if root is not None else shipped_zoo()

    def path(self, entry_id: str) -> Path:
        if not re.match(ID_PATTERN, entry_id):
            raise UserError(f"invalid zoo id {entry_id!r}")
        return self.root / f"{entry_id}.safetensors"

    def ids(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.stem for p in self.root.glob("*.safetensors"))

    def load(self, entry_id: str) -> ZooEntry:
        path = self.path(entry_id)
        if not path.is_file():
            raise UserError(f"zoo entry {entry_id!r} not found in {self.root}")
        return load_source(path)

    def entries(self, family: str | None = None, problems: list[str] | None = None) -> list[ZooEntry]:
        """Every entry (of `family`) after the full check. With `problems` given, an entry that fails
        is skipped and its one-line reason appended there; otherwise the first failure is raised."""
        out = []
        for i in self.ids():
            try:
                entry = self.load(i)
            except UserError as e:
                if problems is None:
                    raise
                problems.append(str(e))
                continue
            if family is None or entry.meta.family == family:
                out.append(entry)
        return out

    def list(self, family: str | None = None, problems: list[str] | None = None) -> list[SourceMeta]:
        return [e.meta for e in self.entries(family, problems)]


def import_entries(paths: Sequence[str | Path], zoo_dir: str | Path, overwrite: bool = False) -> list[Path]:
    """Add zoo files from anywhere: every file is fully checked (header, metadata, hash, shapes) and
    every destination cleared before any is copied; the bytes written are the bytes checked."""
    plan: dict[str, tuple[Path, bytes]] = {}
    for path in paths:
        entry = load_source(path)
        if entry.meta.id in plan:
            raise UserError(f"zoo entry {entry.meta.id} is given twice ({plan[entry.meta.id][0]} and {path})")
        dest = Path(zoo_dir) / f"{entry.meta.id}.safetensors"
        if dest.exists() and not overwrite:
            raise UserError(f"zoo entry {entry.meta.id} already exists in {zoo_dir} (pass --overwrite to replace it)")
        plan[entry.meta.id] = (dest, Path(path).read_bytes())

    def write_checked(entry_id: str, data: bytes) -> Callable[[Path], None]:
        def write(tmp: Path) -> None:
            tmp.write_bytes(data)
            load_source(tmp, expected_id=entry_id)  # the file may have changed since it was checked
        return write

    return [atomic_write(dest, write_checked(i, data)) for i, (dest, data) in plan.items()]


def summary(meta: SourceMeta) -> dict[str, Any]:
    return {
        "id": meta.id,
        "env": meta.family,
        "instance_id": meta.instance.id,
        "seed": meta.seed,
        "algorithm": meta.algorithm,
        "timesteps": meta.timesteps,
        "final_return": meta.final_return,
        "physics": meta.instance.physics,
        "params": meta.instance.params,
    }


def describe(meta: SourceMeta) -> str:
    return json.dumps(json.loads(meta.model_dump_json()), indent=2)
