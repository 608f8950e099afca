"""Stable-Baselines3 / RL Zoo models as zoo sources, read without running any code from them.

An SB3 model zip (`model.save`) holds `data` (JSON; whatever is not plain JSON is a base64 cloudpickle
under `:serialized:`), `policy.pth` (the policy's state dict, `torch.save`), optimizer states and
`_stable_baselines3_version`. RL Zoo keeps VecNormalize's statistics beside it as a pickle
(`vecnormalize.pkl`; `vec_normalize.pkl` on the Hub). What we read, and how:

- `policy.pth` with `torch.load(..., weights_only=True)`: tensors only, no objects.
- `data` with `json.loads`; a `:serialized:` blob is never decoded. Beside it SB3 writes the object's
  first-level fields as plain JSON (or their `str`), e.g. `policy_kwargs.activation_fn` as
  "<class 'torch.nn.modules.activation.ReLU'>", and that is all we read of such fields.
- the VecNormalize pickle through `SafeUnpickler`: an explicit allow-list of the globals a real file
  names, each mapped to a plain attribute container or a checked numpy constructor; anything else
  (e.g. `builtins.open`, `os.system`) is refused before it can be called.

Shapes come from the weights, checked against the target env family's spaces. The deterministic action
path of each algorithm (SB3's `predict(obs, deterministic=True)`) becomes a `SourceActor`:

    PPO, A2C  mlp_extractor.policy_net -> action_net      argmax (Discrete) | mean clipped to bounds (Box)
    SAC       actor.latent_pi -> actor.mu                 tanh, rescaled to bounds
    TD3       actor.mu (Linear/act stack ending in Tanh)  tanh, rescaled to bounds (DDPG is a TD3 in SB3)
    DQN       q_net.q_net                                 argmax of Q
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import pickle
import re
import struct
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from multipolar_cli.envs.base import DEFAULT_PHYSICS, EnvFamily
from multipolar_cli.errors import UserError, described, not_a_file
from multipolar_cli.zoo.sources import SourceActor

# SB3's default `activation_fn` per policy (policies.py, sac/td3/dqn policies.py)
DEFAULT_ACTIVATION = {"ppo": "tanh", "a2c": "tanh", "sac": "relu", "td3": "relu", "dqn": "relu"}
TORCH_ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu"}  # what SourceActor computes

# Bounds: real MLP models are kilobytes to a few MB; these stop a zip bomb or a huge file early.
MAX_ZIP_BYTES = 1 << 30
MAX_MEMBERS = 256  # SB3 writes 5-8 members
MAX_DATA_BYTES = 16 << 20
MAX_POLICY_BYTES = 256 << 20
MAX_VERSION_BYTES = 64
MAX_VECNORMALIZE_BYTES = 16 << 20
MAX_TENSORS = 4096


def _mb(n: int) -> str:
    """A size for messages: whole MB, or the bytes where rounding would hide a difference ("16 MB, more
    than the 16 MB allowed")."""
    return f"{n // (1 << 20)} MB" if n % (1 << 20) == 0 else f"{n:,} bytes"


# ----------------------------------------------------------------------------------------------
# the zip


@dataclass
class SB3Zip:
    """What an SB3 model zip yields without running code: parsed JSON, arrays and its identity."""

    name: str
    sha256: str
    sb3_version: str | None
    data: dict[str, Any]
    state: dict[str, np.ndarray]  # policy.pth, as float32 arrays


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_directory(path: Path, size: int) -> None:
    """Read the end-of-central-directory record ourselves: zipfile would parse every entry of a
    directory with millions of them before we could count them."""
    with open(path, "rb") as f:
        tail_len = min(size, 22 + 65535)  # the record, plus an archive comment of at most 64 KiB
        f.seek(size - tail_len)
        tail = f.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise UserError(f"SB3 model {path.name}: not a zip file (no zip directory at its end)")
    entries, dir_size = struct.unpack("<HI", tail[at + 10:at + 16])  # total entries, directory bytes
    if entries > MAX_MEMBERS or dir_size > MAX_MEMBERS * 1024:
        raise UserError(f"SB3 model {path.name}: a zip of {entries} members ({dir_size} bytes of directory), "
                        f"an SB3 model has fewer than {MAX_MEMBERS}")


def _read_member(zf: zipfile.ZipFile, name: str, limit: int, label: str) -> bytes | None:
    """A member's bytes, at most `limit` of them whatever its header claims (None if absent)."""
    try:
        info = zf.getinfo(name)
    except KeyError:
        return None
    if info.file_size > limit:
        raise UserError(f"SB3 model {label}: member {name} unpacks to {_mb(info.file_size)}, more than the "
                        f"{_mb(limit)} allowed (refused as a possible zip bomb)")
    with zf.open(info) as f:
        raw = f.read(limit + 1)  # a header that lies about the size cannot make us read more
    if len(raw) > limit:
        raise UserError(f"SB3 model {label}: member {name} unpacks to more than {_mb(limit)}")
    return raw


def _check_torch_zip(raw: bytes, label: str) -> None:
    """`policy.pth` is itself a zip (torch.save's format since torch 1.6), whose records torch reads
    into memory whole: refuse compressed or oversized records before torch sees them."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as inner:
            infos = inner.infolist()
    except (zipfile.BadZipFile, ValueError, EOFError):
        raise UserError(f"SB3 model {label}: policy.pth is not in PyTorch's zip format") from None
    if len(infos) > MAX_TENSORS + 16:
        raise UserError(f"SB3 model {label}: policy.pth has {len(infos)} records, more than an MLP policy's")
    if len({i.filename for i in infos}) != len(infos):
        raise UserError(f"SB3 model {label}: policy.pth holds two records of one name, which torch.save never writes")
    if any(i.compress_type != zipfile.ZIP_STORED for i in infos) or sum(i.file_size for i in infos) > len(raw):
        raise UserError(f"SB3 model {label}: policy.pth has compressed records, which torch.save never writes")


def _load_state_dict(raw: bytes, label: str) -> dict[str, np.ndarray]:
    import torch

    _check_torch_zip(raw, label)
    try:
        with warnings.catch_warnings():  # torch's notes on pickle protocols: a refusal below says what matters
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(raw), weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - whatever torch refuses, the user sees why in one line
        raw = str(e)
        text = " ".join(ln.strip() for ln in raw.splitlines() if ln.strip())
        # torch's message advises weights_only=False ("arbitrary code execution") and filing an issue;
        # what the file holds is the part after "WeightsUnpickler error:", or (a blocked module) the
        # paragraph between that advice and the pointer to the documentation
        if "WeightsUnpickler error:" in text:
            why = text.split("WeightsUnpickler error:", 1)[1].strip()
        else:
            paragraphs = [" ".join(p.split()) for p in re.split(r"\n\s*\n", raw) if p.strip()]
            why = next((p for p in paragraphs if not p.startswith(("Weights only load failed", "Check the "))), text)
        why = re.split(r"(?<=\.) (?=[A-Z])", why)[0] or type(e).__name__  # its first sentence, not the advice after
        raise UserError(f"SB3 model {label}: policy.pth refused by torch's weights-only loader ({why[:160]})") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise UserError(f"SB3 model {label}: policy.pth is not a state dict of tensors")
    if len(state) > MAX_TENSORS:
        raise UserError(f"SB3 model {label}: policy.pth has {len(state)} tensors, more than an MLP policy's")
    out = {}
    for k, v in state.items():
        if v.layout != torch.strided or v.device.type != "cpu":  # sparse or meta: no plain array of numbers
            raise UserError(f"SB3 model {label}: parameter {k} is a {v.layout} tensor on {v.device.type}, not a "
                            "dense one")
        if not v.is_floating_point():
            raise UserError(f"SB3 model {label}: parameter {k} is a {v.dtype} tensor, not floating point")
        # a view keeps its strides through torch.save: 4 stored bytes can expand to 10^12 numbers
        stored = v.untyped_storage().nbytes() // v.element_size()
        if v.numel() > max(stored, 1):
            raise UserError(f"SB3 model {label}: parameter {k} holds {v.numel():,} numbers but stores {stored:,} "
                            "(an expanded view)")
        out[k] = v.detach().to(torch.float32).numpy().copy()
    return out


def read_sb3_zip(path: str | Path) -> SB3Zip:
    """Open an SB3 model zip: `data` as JSON, `policy.pth` as tensors; nothing else is read."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"SB3 model {path} {not_a_file(path)}")
    size = path.stat().st_size
    if size > MAX_ZIP_BYTES:
        raise UserError(f"SB3 model {path.name}: {_mb(size)}, more than the {_mb(MAX_ZIP_BYTES)} allowed")
    _check_directory(path, size)
    label = path.name
    try:
        with zipfile.ZipFile(path) as zf:
            # two members of one name: Python's zipfile reads the last, other readers (a scanner) the first
            names = [i.filename for i in zf.infolist()]
            twice = next((n for n in ("data", "policy.pth", "_stable_baselines3_version") if names.count(n) > 1), None)
            if twice is not None:
                raise UserError(f"SB3 model {label}: the zip holds {names.count(twice)} members named {twice} "
                                "(which one is read depends on the reader)")
            data_raw = _read_member(zf, "data", MAX_DATA_BYTES, label)
            policy_raw = _read_member(zf, "policy.pth", MAX_POLICY_BYTES, label)
            version_raw = _read_member(zf, "_stable_baselines3_version", MAX_VERSION_BYTES, label)
    except UserError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, RuntimeError,
            NotImplementedError) as e:  # corrupt, truncated, encrypted or an unknown compression
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"SB3 model {label}: not a readable zip file ({first})") from None
    if data_raw is None or policy_raw is None:
        missing = " and ".join(n for n, r in (("data", data_raw), ("policy.pth", policy_raw)) if r is None)
        raise UserError(f"SB3 model {label}: no {missing} in the zip (truncated, or not a Stable-Baselines3 model)")
    try:
        data = json.loads(data_raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:  # (a ValueError too: an int of 5,000 digits, past Python's limit)
        raise UserError(f"SB3 model {label}: its data member is not JSON this reads ({str(e)[:120]})") from None
    except RecursionError:  # json's decoder recurses per level: '[' * 100000 fits in MAX_DATA_BYTES
        raise UserError(f"SB3 model {label}: its data member nests JSON too deeply") from None
    if not isinstance(data, dict):
        raise UserError(f"SB3 model {label}: its data member is not a JSON object")
    version = None
    if version_raw is not None:
        text = version_raw.decode("utf-8", "replace").strip()
        version = text if re.fullmatch(r"[0-9A-Za-z.+_-]{1,32}", text) else None
    return SB3Zip(name=label, sha256=sha256_file(path), sb3_version=version, data=data,
                  state=_load_state_dict(policy_raw, label))


# ----------------------------------------------------------------------------------------------
# VecNormalize statistics, through an allow-list unpickler


class _Frozen(type):
    """The type of the stand-in classes: a BUILD on a class itself sets its slot state with setattr,
    which would change the stand-in for every later load. Refused."""

    def __setattr__(cls, name: str, value: Any) -> None:
        raise pickle.UnpicklingError(f"it sets an attribute of {cls.__name__}")

    def __delattr__(cls, name: str) -> None:
        raise pickle.UnpicklingError(f"it deletes an attribute of {cls.__name__}")


class _Record(metaclass=_Frozen):
    """A pickled object's state as a plain attribute bag, standing in for the class it names:
    nothing of that class (its __init__, __setstate__, properties) ever runs."""

    kind = "object"

    def __new__(cls, *args: Any, **kwargs: Any) -> _Record:  # NEWOBJ calls only this, not __init__
        obj = super().__new__(cls)
        obj.fields: dict[str, Any] = {}
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if args or kwargs:  # a REDUCE call with arguments: not what a real file does
            raise pickle.UnpicklingError(f"{self.kind} built with arguments")

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and state[1] is None:  # (dict, slotstate)
            state = state[0]
        if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
            raise pickle.UnpicklingError(f"{self.kind} with a state that is not a dict of names")
        self.fields = dict(state)


class _VecNormalizeState(_Record):
    kind = "VecNormalize"


class _RunningMeanStdState(_Record):
    kind = "RunningMeanStd"


class _SpaceState(_Record):
    kind = "gym space"


class _Opaque(metaclass=_Frozen):
    """A random generator's pickled state (a space that was sampled): accepted and ignored."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


class _NDArray(metaclass=_Frozen):
    """Stands for `numpy.ndarray` as the argument of `_reconstruct`; never constructs anything."""


class _Function(metaclass=_Frozen):
    """A stand-in function: a function's attributes (its __dict__, __defaults__) are a pickle's to set
    with BUILD; this callable has none."""

    __slots__ = ("_fn",)

    def __init__(self, fn: Callable[..., Any]) -> None:
        object.__setattr__(self, "_fn", fn)

    def __setattr__(self, name: str, value: Any) -> None:
        raise pickle.UnpicklingError(f"it sets an attribute of {self._fn.__name__}")

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self._fn(*args, **kwargs)


_NUMERIC_KINDS = "biuf"  # bool, int, uint, float: no object, void/structured, string or datetime


def _describe(v: Any) -> str:
    return str(v) if isinstance(v, np.dtype) and v.names is None else described(v)


def _dtype(name: Any, align: Any = False, copy: Any = True) -> np.dtype:
    if not isinstance(name, str) or not re.fullmatch(r"[<>|=]?(b1|[iu][1248]|f[248])", name):
        raise pickle.UnpicklingError(f"numpy dtype {_describe(name)} is not a plain number type")
    return np.dtype(name)


def _checked_dtype(dtype: Any) -> np.dtype:
    if not isinstance(dtype, np.dtype) or dtype.kind not in _NUMERIC_KINDS or dtype.names is not None:
        raise pickle.UnpicklingError(f"array of dtype {_describe(dtype)}, not a plain number type")
    return dtype


def _reconstruct(cls: Any, shape: Any, typecode: Any) -> np.ndarray:
    # ndarray.__reduce__ always writes _reconstruct(ndarray, (0,), b'b'); the BUILD that follows
    # (ndarray.__setstate__) fills it from raw bytes of a dtype only `_dtype` can have made
    if cls is not _NDArray or shape != (0,) or typecode != b"b":
        raise pickle.UnpicklingError("an array reconstruction that numpy does not write")
    return np.ndarray.__new__(np.ndarray, (0,), np.uint8)


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    """numpy's protocol-5 array reduction (pickle protocol 5, Python 3.14's default)."""
    dtype = _checked_dtype(dtype)
    if isinstance(buf, pickle.PickleBuffer):
        buf = bytes(buf.raw())
    if not isinstance(buf, (bytes, bytearray)) or order not in ("C", "F") or not isinstance(shape, tuple) \
            or not all(isinstance(n, int) and n >= 0 for n in shape) \
            or math.prod(shape) * dtype.itemsize != len(buf):
        raise pickle.UnpicklingError("an array buffer that does not match its shape")
    return np.frombuffer(bytes(buf), dtype).reshape(shape, order=order).copy()


def _scalar(dtype: Any, data: Any) -> np.generic:
    dtype = _checked_dtype(dtype)
    if not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise pickle.UnpicklingError("a numpy scalar whose bytes do not match its dtype")
    return np.frombuffer(data, dtype)[0]


def _allowed_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): _NDArray,
        ("numpy", "dtype"): _Function(_dtype),
        ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): _VecNormalizeState,
        ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): _RunningMeanStdState,
    }
    for core in ("numpy.core", "numpy._core"):  # numpy 1.x and 2.x names
        allowed[(f"{core}.multiarray", "_reconstruct")] = _Function(_reconstruct)
        allowed[(f"{core}.multiarray", "scalar")] = _Function(_scalar)
        allowed[(f"{core}.numeric", "_frombuffer")] = _Function(_frombuffer)
    for pkg in ("gymnasium", "gym"):  # the env's spaces, pickled with VecNormalize
        for module, cls in (("box", "Box"), ("discrete", "Discrete"), ("multi_discrete", "MultiDiscrete"),
                            ("multi_binary", "MultiBinary"), ("dict", "Dict"), ("tuple", "Tuple")):
            allowed[(f"{pkg}.spaces.{module}", cls)] = _SpaceState
    # a space's random generator, when it was sampled (numpy's Generator / RandomState pickling)
    for module, name in (("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
                         ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random.bit_generator", "SeedSequence"),
                         ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
                         ("numpy.random._pcg64", "PCG64"), ("numpy.random._pcg64", "PCG64DXSM"),
                         ("numpy.random._mt19937", "MT19937"), ("numpy.random._philox", "Philox"),
                         ("numpy.random._sfc64", "SFC64"), ("numpy.random.mtrand", "RandomState"),
                         ("numpy.random", "__RandomState_ctor")):  # numpy < 1.17
        allowed[(module, name)] = _Opaque
    return allowed


ALLOWED_GLOBALS = _allowed_globals()


class SafeUnpickler(pickle.Unpickler):
    """Resolves only the globals of `ALLOWED_GLOBALS`, to stand-ins: no class or function from the
    file's own choosing is ever looked up, so loading cannot run code. The stand-ins are frozen
    (`_Frozen`, `_Function`): no load can change them for the next."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"it asks for {module[:64]}.{name[:64]}, which no VecNormalize file needs "
                                         "(loading it could run code)") from None

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("it refers to persistent objects")


@dataclass
class VecNormStats:
    """What SB3's VecNormalize.normalize_obs uses: clip((obs - mean) / sqrt(var + epsilon), -clip, clip)."""

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float
    norm_obs: bool
    sha256: str
    name: str


def _number(value: Any, what: str, label: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise UserError(f"VecNormalize file {label}: {what} is not a number")
    try:
        value = float(value)
    except OverflowError:  # an int past float's range
        value = math.inf
    if not math.isfinite(value) or value <= 0:
        raise UserError(f"VecNormalize file {label}: {what} = {value} is not a positive finite number")
    return value


def read_vecnormalize(path: str | Path) -> VecNormStats:
    """A VecNormalize pickle (`VecNormalize.save`) through `SafeUnpickler`: its observation statistics."""
    path = Path(path)
    label = path.name
    if not path.is_file():
        raise UserError(f"VecNormalize file {path} {not_a_file(path)}")
    size = path.stat().st_size
    if size > MAX_VECNORMALIZE_BYTES:
        raise UserError(f"VecNormalize file {label}: {_mb(size)}, more than the {_mb(MAX_VECNORMALIZE_BYTES)} allowed")
    raw = path.read_bytes()
    try:
        obj = SafeUnpickler(io.BytesIO(raw)).load()
    except pickle.UnpicklingError as e:
        raise UserError(f"VecNormalize file {label}: refused, {str(e).splitlines()[0] if str(e) else 'malformed'}") \
            from None
    except Exception as e:  # noqa: BLE001 - a truncated or garbled pickle, with no code run to get here
        raise UserError(f"VecNormalize file {label}: not a readable pickle ({type(e).__name__})") from None
    if not isinstance(obj, _VecNormalizeState):
        raise UserError(f"VecNormalize file {label}: holds a {getattr(obj, 'kind', type(obj).__name__)}, "
                        "not a saved VecNormalize")
    f = obj.fields
    rms = f.get("obs_rms")
    if isinstance(rms, dict) or f.get("norm_obs_keys") is not None:
        raise UserError(f"VecNormalize file {label}: statistics per key of dict observations, which sources "
                        "do not support")
    if not isinstance(rms, _RunningMeanStdState):
        raise UserError(f"VecNormalize file {label}: no observation statistics (obs_rms)")
    mean, var = rms.fields.get("mean"), rms.fields.get("var")
    for what, a in (("obs_rms.mean", mean), ("obs_rms.var", var)):
        if not isinstance(a, np.ndarray) or a.ndim != 1 or a.dtype.kind != "f":
            raise UserError(f"VecNormalize file {label}: {what} is not a 1-D float array")
        if not np.all(np.isfinite(a)):
            raise UserError(f"VecNormalize file {label}: {what} holds non-finite numbers")
    if mean.shape != var.shape or np.any(var < 0):
        raise UserError(f"VecNormalize file {label}: obs_rms.mean and obs_rms.var do not fit (shapes "
                        f"{mean.shape}, {var.shape}, or a negative variance)")
    norm_obs = f.get("norm_obs", True)
    if not isinstance(norm_obs, (bool, np.bool_)):
        raise UserError(f"VecNormalize file {label}: norm_obs is not a boolean")
    return VecNormStats(mean=mean.astype(np.float64), var=var.astype(np.float64),
                        clip_obs=_number(f.get("clip_obs", 10.0), "clip_obs", label),
                        epsilon=_number(f.get("epsilon", 1e-8), "epsilon", label),
                        norm_obs=bool(norm_obs), sha256=hashlib.sha256(raw).hexdigest(), name=label)


VECNORMALIZE_NAMES = ("vecnormalize.pkl", "vec_normalize.pkl")  # RL Zoo's and huggingface_sb3's names


def nearby_vecnormalize(zip_path: str | Path) -> list[Path]:
    """VecNormalize files where RL Zoo (`<env>.zip` beside `<env>/vecnormalize.pkl`) and huggingface_sb3
    (`vec_normalize.pkl` beside the zip) put them."""
    zip_path = Path(zip_path)
    folders = [zip_path.parent, zip_path.parent / zip_path.stem]
    return [p for d in folders for n in VECNORMALIZE_NAMES if (p := d / n).is_file()]


def find_vecnormalize(zip_path: str | Path, given: Path | None = None,
                      ignore: bool = False) -> tuple[Path | None, bool]:
    """The VecNormalize file to use with a model: `given`, else the one beside it (None with `ignore`).
    Returns (path, found beside the model)."""
    if given is not None:
        if ignore:
            raise UserError("--vecnormalize and --no-vecnormalize exclude each other")
        return given, False
    found = [] if ignore else nearby_vecnormalize(zip_path)
    if len(found) > 1:
        raise UserError(f"several VecNormalize files beside {Path(zip_path).name} ({', '.join(map(str, found))}): "
                        "choose one with --vecnormalize")
    return (found[0], True) if found else (None, False)


# ----------------------------------------------------------------------------------------------
# the policy


def _serialized(value: Any) -> bool:
    return isinstance(value, dict) and ":serialized:" in value


def _readable(value: Any) -> dict[str, Any] | None:
    """A data field as plain JSON: itself, or for a `:serialized:` one the first-level fields SB3 wrote
    beside the blob (never the blob)."""
    if not isinstance(value, dict):
        return None
    return {k: v for k, v in value.items() if k not in (":serialized:", ":type:")}


def _class_name(text: Any) -> str | None:
    """"<class 'torch.nn.modules.activation.ReLU'>" -> "ReLU"."""
    m = re.fullmatch(r"<class '([\w.]+)'>", text) if isinstance(text, str) else None
    return m.group(1).rsplit(".", 1)[-1] if m else None


def detect_algorithm(model: SB3Zip) -> str:
    """From the parameter names (ground truth), checked against the policy class's module."""
    keys = model.state.keys()

    def has(prefix: str) -> bool:
        return any(k.startswith(prefix) for k in keys)

    label = f"SB3 model {model.name}"
    if has("actor.latent_pi.") or "actor.mu.weight" in keys:
        algo = "sac"
    elif has("actor.mu."):
        algo = "td3"
    elif has("q_net.q_net."):
        algo = "dqn"
    elif has("mlp_extractor.") or has("action_net."):
        d = model.data
        if "n_epochs" in d and "clip_range" in d:
            algo = "ppo"
        elif not any(k in d for k in ("n_epochs", "clip_range", "cg_max_steps")):
            algo = "a2c"
        else:
            raise UserError(f"{label}: an actor-critic model that is neither PPO nor A2C (e.g. TRPO); "
                            "only PPO, A2C, SAC, TD3 and DQN are supported")
    elif has("features_extractor.") or has("pi_features_extractor."):
        raise UserError(f"{label}: a policy with a CNN or custom feature extractor; only MLP policies on flat "
                        "observations can be imported")
    else:
        raise UserError(f"{label}: parameters {sorted(keys)[:3]}... are not those of an SB3 PPO, A2C, SAC, TD3 "
                        "or DQN policy")
    module = (_readable(model.data.get("policy_class")) or {}).get("__module__")
    expected = {"ppo": "stable_baselines3.common.policies", "a2c": "stable_baselines3.common.policies",
                "sac": "stable_baselines3.sac.policies", "td3": "stable_baselines3.td3.policies",
                "dqn": "stable_baselines3.dqn.policies"}[algo]
    if module is not None and module != expected:
        raise UserError(f"{label}: its policy class comes from {module}, not from Stable-Baselines3's "
                        f"{algo.upper()} ({expected}); only SB3's own MLP policies are supported")
    return algo


def _check_policy_kwargs(model: SB3Zip, algo: str) -> None:
    """Refuse what changes the action path beyond an MLP: gSDE, squashing PPO, custom extractors."""
    label = f"SB3 model {model.name}"
    pk = model.data.get("policy_kwargs")
    fields = pk if isinstance(pk, dict) and not _serialized(pk) else (_readable(pk) or {})
    if model.data.get("use_sde") is True or fields.get("use_sde") is True:
        raise UserError(f"{label}: trained with gSDE (use_sde=True), whose action path sources do not support")
    if fields.get("squash_output") is True:
        raise UserError(f"{label}: a squashed-output {algo.upper()} policy (squash_output=True) is not supported")
    extractor = fields.get("features_extractor_class")
    if extractor is not None and _class_name(extractor) != "FlattenExtractor":
        raise UserError(f"{label}: features_extractor_class {extractor!s} is not supported; only MLP policies on "
                        "flat observations can be imported")


def choose_activation(model: SB3Zip, algo: str, override: str | None) -> tuple[str, str]:
    """(activation, where it came from). SB3 writes `policy_kwargs` with a class in it (activation_fn)
    as a serialized blob, but lists its first-level fields beside it: if `activation_fn` is not among
    them, the policy used SB3's default."""
    label = f"SB3 model {model.name}"
    if override is not None:
        if override not in ("tanh", "relu"):
            raise UserError(f"--activation {override!r}: choose tanh or relu")
        return override, "--activation"
    pk = model.data.get("policy_kwargs")
    default = DEFAULT_ACTIVATION[algo]
    if pk is None or (isinstance(pk, dict) and not _serialized(pk)):
        return default, f"SB3's default for {algo.upper()}: policy_kwargs sets none"
    fields = _readable(pk)
    if not fields:  # a blob with no fields beside it: we cannot know without unpickling it
        return default, (f"SB3's default for {algo.upper()}, assumed: policy_kwargs is not readable without "
                         "unpickling (pass --activation if the model used another)")
    if "activation_fn" not in fields:
        return default, f"SB3's default for {algo.upper()}: policy_kwargs sets none"
    name = _class_name(fields["activation_fn"])
    if name is None:
        raise UserError(f"{label}: cannot tell its activation from policy_kwargs.activation_fn = "
                        f"{str(fields['activation_fn'])[:80]!r}; pass --activation tanh or relu if you know it")
    if name not in TORCH_ACTIVATIONS:
        raise UserError(f"{label}: activation {name} is not supported (sources compute tanh or relu)")
    return TORCH_ACTIVATIONS[name], f"policy_kwargs.activation_fn = {name}"


def _linear_stack(state: dict[str, np.ndarray], prefix: str, label: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """An nn.Sequential of Linear layers at indices 0, 2, 4, ... with parameter-free activations between
    (SB3's create_mlp and MlpExtractor); anything else is not an MLP we can represent."""
    found: dict[int, dict[str, np.ndarray]] = {}
    for k, v in state.items():
        if not k.startswith(prefix):
            continue
        m = re.fullmatch(r"(\d+)\.(weight|bias)", k[len(prefix):])
        if m is None:
            raise UserError(f"SB3 model {label}: parameter {k} is not a Linear layer's; not a plain MLP policy")
        found.setdefault(int(m.group(1)), {})[m.group(2)] = v
    if sorted(found) != list(range(0, 2 * len(found), 2)):
        raise UserError(f"SB3 model {label}: layers {prefix}{sorted(found)} are not Linear/activation pairs; "
                        "not a plain MLP policy")
    return [_linear(found[i], f"{prefix}{i}", label) for i in sorted(found)]


def _linear(params: dict[str, np.ndarray], name: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    w = params.get("weight")
    if w is None or w.ndim != 2:
        raise UserError(f"SB3 model {label}: {name} has no 2-D weight; not a Linear layer")
    b = params.get("bias", np.zeros(w.shape[0], np.float32))  # create_mlp(with_bias=False)
    if b.shape != (w.shape[0],):
        raise UserError(f"SB3 model {label}: {name} has a bias of shape {b.shape} for {w.shape[0]} outputs")
    return w, b


def _single(state: dict[str, np.ndarray], prefix: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    params = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if set(params) - {"weight", "bias"}:
        raise UserError(f"SB3 model {label}: {prefix[:-1]} is not a single Linear layer "
                        f"({', '.join(sorted(prefix + p for p in params))}); gSDE or a custom head is not supported")
    return _linear(params, prefix[:-1], label)


# each algorithm's parameters: the actor's, and the rest we know to ignore (critics, targets, log_std)
KNOWN_PREFIXES = {
    "ppo": ("mlp_extractor.policy_net.", "mlp_extractor.value_net.", "action_net.", "value_net.", "log_std"),
    "sac": ("actor.latent_pi.", "actor.mu.", "actor.log_std.", "critic.", "critic_target."),
    "td3": ("actor.mu.", "actor_target.mu.", "critic.", "critic_target."),
    "dqn": ("q_net.q_net.", "q_net_target.q_net."),
}
KNOWN_PREFIXES["a2c"] = KNOWN_PREFIXES["ppo"]


def actor_layers(model: SB3Zip, algo: str, discrete: bool) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """The Linear layers of the deterministic action path, and its output rule."""
    label = model.name
    state = model.state
    for k in state:
        if "features_extractor" in k:
            raise UserError(f"SB3 model {label}: a policy with a CNN or custom feature extractor ({k}); only "
                            "MLP policies on flat observations can be imported")
        if not k.startswith(KNOWN_PREFIXES[algo]):
            raise UserError(f"SB3 model {label}: unexpected parameter {k} for an {algo.upper()} MLP policy")
    if algo in ("ppo", "a2c"):
        log_std = state.get("log_std")
        if log_std is not None and log_std.ndim != 1:  # gSDE keeps a (latent, action) matrix
            raise UserError(f"SB3 model {label}: trained with gSDE (log_std {log_std.shape}), not supported")
        layers = _linear_stack(state, "mlp_extractor.policy_net.", label)
        layers.append(_single(state, "action_net.", label))
        return layers, "argmax" if discrete else "clip"
    if algo == "sac":
        if "actor.mu.0.weight" in state:  # use_sde wraps mu in Sequential(Linear, Hardtanh)
            raise UserError(f"SB3 model {label}: a SAC actor trained with gSDE, not supported")
        layers = _linear_stack(state, "actor.latent_pi.", label)
        layers.append(_single(state, "actor.mu.", label))
        return layers, "tanh"
    if algo == "td3":  # actor.mu = create_mlp(..., squash_output=True): Linear, act, ..., Linear, Tanh
        return _linear_stack(state, "actor.mu.", label), "tanh"
    return _linear_stack(state, "q_net.q_net.", label), "argmax"


def _parse_array(text: Any) -> np.ndarray | None:
    """numpy's str() of a small array, "[-1. -1. -8.]", as SB3 writes a space's bounds beside its blob."""
    if not isinstance(text, str) or "..." in text:
        return None
    try:
        return np.asarray([float(t) for t in text.replace("[", " ").replace("]", " ").split()])
    except ValueError:
        return None


def _space(data: dict[str, Any], key: str) -> tuple[str | None, dict[str, Any]]:
    """A serialized space's class name and the plain fields SB3 wrote beside its blob."""
    field = data.get(key)
    if not isinstance(field, dict):
        return None, {}
    return _class_name(field.get(":type:")), _readable(field) or {}


def _check_spaces(model: SB3Zip, obs_spec: Any, act_spec: Any) -> None:
    """The model's own spaces, as far as plain fields tell them, against the env's."""
    label = f"SB3 model {model.name}"
    obs_type, obs = _space(model.data, "observation_space")
    if obs_type is not None and obs_type != "Box":
        raise UserError(f"{label}: observes a {obs_type} space; only flat Box observations are supported")
    if isinstance(obs.get("_shape"), list) and obs["_shape"] != obs_spec.shape:
        shape = str(tuple(obs["_shape"][:8]))[:-1] + (", ...)" if len(obs["_shape"]) > 8 else ")")  # (a 10^6-long one)
        raise UserError(f"{label}: observes shape {shape[:200]}, the env gives {tuple(obs_spec.shape)}")
    act_type, act = _space(model.data, "action_space")
    if act_type is not None and act_type not in ("Box", "Discrete"):
        raise UserError(f"{label}: acts in a {act_type} space; only Discrete and Box actions are supported")
    env_kind = "Discrete" if act_spec.kind == "discrete" else "Box"
    if act_type is not None and act_type != env_kind:
        raise UserError(f"{label}: acts in a {act_type} space, the env's actions are {env_kind}")
    if act_spec.kind == "discrete":
        n = str(act.get("n", ""))
        if n and not re.fullmatch(r"[0-9]{1,18}", n):  # (str.isdigit takes '²'; int() refuses 5,000 digits)
            raise UserError(f"{label}: its action_space's n, {n[:40]!r}, is not a number of actions")
        if n and int(n) != act_spec.n:
            raise UserError(f"{label}: chooses among {n} actions, the env has {act_spec.n}")
        return
    low, high = _parse_array(act.get("low")), _parse_array(act.get("high"))
    env_low, env_high = np.asarray(act_spec.low, dtype=np.float64), np.asarray(act_spec.high, dtype=np.float64)
    for mine, env in ((low, env_low), (high, env_high)):
        if mine is not None and (mine.shape != env.shape or not np.allclose(mine, env, rtol=1e-6, atol=1e-6)):
            raise UserError(f"{label}: trained with action bounds [{act.get('low')}, {act.get('high')}], the "
                            f"env's are [{env_low.tolist()}, {env_high.tolist()}]")


def _plain(value: Any, depth: int = 0) -> bool:
    """Small, finite, plain JSON: what may go into a zoo file's hyperparameters."""
    if value is None or isinstance(value, (bool, int)):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, str):
        return len(value) <= 200
    if depth >= 3:
        return False
    if isinstance(value, list):
        return len(value) <= 64 and all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return len(value) <= 64 and all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


HYPERPARAMETERS = (
    "learning_rate", "gamma", "n_envs", "n_steps", "batch_size", "n_epochs", "gae_lambda", "clip_range",
    "clip_range_vf", "normalize_advantage", "ent_coef", "vf_coef", "max_grad_norm", "target_kl", "use_sde",
    "sde_sample_freq", "buffer_size", "learning_starts", "tau", "gradient_steps", "optimize_memory_usage",
    "target_entropy", "target_update_interval", "policy_delay", "target_noise_clip", "target_policy_noise",
    "exploration_initial_eps", "exploration_final_eps", "exploration_fraction",
)


def hyperparameters(data: dict[str, Any]) -> dict[str, Any]:
    """The training settings `data` holds as plain JSON (a schedule is a blob, and left out)."""
    out = {k: data[k] for k in HYPERPARAMETERS if k in data and not _serialized(data[k]) and _plain(data[k])}
    pk = data.get("policy_kwargs")
    fields = pk if isinstance(pk, dict) and not _serialized(pk) else _readable(pk)
    if fields is not None:
        out["policy_kwargs"] = {k: v for k, v in fields.items() if _plain(v)}
    return out


def default_entry_id(zip_path: str | Path) -> str:
    """`sb3-<zip stem>`, lowercased and cut to the zoo id pattern."""
    stem = re.sub(r"[^a-z0-9_.-]+", "-", Path(zip_path).stem.lower()).strip("-._")
    return f"sb3-{stem}"[:128].rstrip("-._") if stem else "sb3-model"


def load_sb3(zip_path: Path, family: EnvFamily, params: dict[str, float], physics: str = DEFAULT_PHYSICS,
             vecnormalize: Path | None = None, activation: str | None = None, *, instance_id: int = -1,
             instance_file: str | None = None, entry_id: str | None = None) -> tuple[SourceActor, dict]:
    """An SB3 model zip (and its VecNormalize file) as a source for `family` at `params`, with the
    metadata `zoo.store.save_source` takes. Nothing from either file is executed.

    instance_id / instance_file: where `params` came from (-1 and None: not from an instances file,
    e.g. the stock env). entry_id: the zoo id (default `sb3-<zip stem>`).
    """
    from multipolar_cli.envs.instances import Instance
    from multipolar_cli.zoo.store import env_spaces

    zip_path = Path(zip_path)
    family.check_params(params)
    family.check_physics(physics)
    model = read_sb3_zip(zip_path)
    label = f"SB3 model {model.name}"
    algo = detect_algorithm(model)
    _check_policy_kwargs(model, algo)
    act_name, act_from = choose_activation(model, algo, activation)
    obs_spec, act_spec = env_spaces(family, params, physics)
    if obs_spec.kind != "box" or len(obs_spec.shape) != 1:
        raise UserError(f"{family.name} observations are {obs_spec.kind} {obs_spec.shape}, not a flat vector")
    discrete = act_spec.kind == "discrete"
    if algo == "dqn" and not discrete:
        raise UserError(f"{label}: a DQN model, but {family.name} has continuous actions")
    if algo in ("sac", "td3") and discrete:
        raise UserError(f"{label}: a {algo.upper()} model, but {family.name} has discrete actions")
    layers, output = actor_layers(model, algo, discrete)
    _check_spaces(model, obs_spec, act_spec)
    obs_dim = obs_spec.shape[0]
    act_dim = act_spec.n if discrete else int(np.prod(act_spec.shape))
    if layers[0][0].shape[1] != obs_dim:
        raise UserError(f"{label}: its first layer takes {layers[0][0].shape[1]} inputs, {family.name} observes "
                        f"{obs_dim}")
    if layers[-1][0].shape[0] != act_dim:
        raise UserError(f"{label}: its last layer gives {layers[-1][0].shape[0]} outputs, {family.name} has "
                        f"{act_dim} action{'s' if discrete else ' dimensions'}")
    norm = read_vecnormalize(vecnormalize) if vecnormalize is not None else None
    rms = norm if norm is not None and norm.norm_obs else None
    if rms is not None and rms.mean.shape != (obs_dim,):
        raise UserError(f"VecNormalize file {norm.name}: statistics for {rms.mean.shape[0]} observations, "
                        f"{family.name} observes {obs_dim}")
    try:
        actor = SourceActor(
            weights=[w for w, _ in layers], biases=[b for _, b in layers], activation=act_name, output=output,
            obs_mean=None if rms is None else rms.mean, obs_var=None if rms is None else rms.var,
            obs_clip=rms.clip_obs if rms is not None else 10.0, obs_epsilon=rms.epsilon if rms is not None else 1e-8,
            action_low=None if discrete else np.asarray(act_spec.low, dtype=np.float32),
            action_high=None if discrete else np.asarray(act_spec.high, dtype=np.float32),
        )
    except ValueError as e:
        raise UserError(f"{label}: {e}") from None
    seed = model.data.get("seed")
    steps = model.data.get("num_timesteps")
    params = {k: float(v) for k, v in params.items()}
    key = Instance(id=0, params=params, physics=physics).key(family.name)  # the dynamics' identity: no id in it
    meta = {
        "id": entry_id or default_entry_id(zip_path),
        "family": family.name,
        "env_id": family.env_id,
        "instance": {"id": instance_id, "params": params, "key": key, "file": instance_file, "physics": physics},
        "algorithm": algo,
        "hyperparameters": hyperparameters(model.data),
        "seed": seed if isinstance(seed, int) and not isinstance(seed, bool) else 0,
        "timesteps": steps if isinstance(steps, int) and not isinstance(steps, bool) and steps >= 0 else 0,
        "final_return": None,  # SB3 keeps its episode returns in a serialized deque
        "n_train_episodes": 0,
        "observation_space": obs_spec.model_dump(),
        "action_space": act_spec.model_dump(),
        "provenance": {
            "kind": "sb3",
            "file": model.name,
            "sha256": model.sha256,
            "sb3_version": model.sb3_version,
            "activation_from": act_from,
            "vecnormalize_file": None if norm is None else norm.name,
            "vecnormalize_sha256": None if norm is None else norm.sha256,
            "vecnormalize_norm_obs": None if norm is None else norm.norm_obs,
        },
    }
    return actor, meta


def import_sb3(zip_path: Path, family: EnvFamily, instance: Any, zoo_dir: str | Path, entry_id: str | None = None,
               overwrite: bool = False, vecnormalize: Path | None = None, activation: str | None = None,
               instance_file: str | None = None) -> Path:
    """`load_sb3` saved into `zoo_dir` as one zoo entry. `instance`: an `envs.instances.Instance` (of
    `instance_file`), or None for the stock env (`family.default_params()`, recorded as instance -1)."""
    from multipolar_cli.zoo.store import save_source

    if instance is None:
        params = family.default_params()
        if params is None:
            raise UserError(f"{family.name} has no stock parameters to import a model on; give the instance it "
                            "was trained on (--instance FILE --id N)")
        inst_id, physics, instance_file = -1, DEFAULT_PHYSICS, None
    else:
        params, inst_id, physics = instance.params, instance.id, instance.physics
    actor, meta = load_sb3(zip_path, family, params, physics, vecnormalize, activation, instance_id=inst_id,
                           instance_file=instance_file, entry_id=entry_id)
    return save_source(zoo_dir, actor, meta, overwrite=overwrite)
