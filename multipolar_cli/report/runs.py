"""Run folders as `report` reads them, and the one key that groups them.

A run counts only when its status.json says "done" and the episode file it is scored from agrees
with it: as many episodes as the status counted, trained for the steps it recorded, none ending
after them. Every other folder that looks like a run is skipped with its reason, never silently and
never with a traceback. An episode file with no episodes is a run with zero episodes (n/a at every
budget).
"""

from __future__ import annotations

import csv
import io
import math
import os
import stat
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from safetensors import SafetensorError, safe_open

from multipolar_cli.errors import UserError, described
from multipolar_cli.fileio import load_json, owner_gone, small_json

# = multipolar_cli.envs.DEFAULT_PHYSICS, not imported from there: that would import gymnasium
DEFAULT_PHYSICS = "correct"
DEFAULT_DESIGN = "random"  # a run's config.json without a "design": source sets drawn at random (the paper's)
METHOD_ORDER = ["mlp", "rpl", "a2t", "a2t-logits", "multipolar", "multipolar-fixed-agg", "multipolar-no-aux-state"]
# the paper's env names, in its Table 7 order (our family names as keys)
PAPER_ENVS = {"cartpole": "CartPole", "acrobot": "Acrobot", "lunarlander": "LunarLander", "hopper": "Hopper",
              "ant": "Ant", "pendulum-swingup": "InvertedPendulumSwingup"}
RUN_FILES = frozenset({"config.json", "status.json", "episodes.safetensors", "episodes.csv"})
# what each run key read from a run's files must be: the report groups, sorts and counts by them
_NAME, _TEXT, _COUNT = "a non-empty string", "a string", "a non-negative integer"
_KEYS = {"name": _NAME, "env": _NAME, "method": _NAME, "k": _COUNT, "seed": _COUNT, "target": _COUNT,
         "trained_steps": _COUNT, "budget": _COUNT, "csv_bytes": _COUNT, "config": _TEXT, "physics": _TEXT,
         "design": _TEXT}
_OPTIONAL = frozenset({"trained_steps", "budget", "csv_bytes", "config", "physics", "design"})  # older files lack them


@dataclass
class Run:
    name: str
    env: str
    method: str
    k: int
    seed: int
    target: int
    timesteps: np.ndarray  # episode end, in env steps
    returns: np.ndarray
    trained_steps: int | None = None  # how far the run trained; a budget beyond it is not scored
    budget: int | None = None  # the --timesteps it was given
    config: str | None = None  # digest of its hyperparameters and instances file
    physics: str = DEFAULT_PHYSICS  # the target's physics ("correct", or e.g. "original" for CartPole)
    design: str = DEFAULT_DESIGN  # how its source sets were chosen (e.g. "4-high")


class Group(NamedTuple):
    """What runs are pooled by, everywhere in the report: tables, pairing, curves, the paper layout."""

    env: str
    physics: str
    method: str
    k: int
    design: str


def group_key(run: Run) -> Group:
    return Group(run.env, run.physics, run.method, run.k, run.design)


def env_order(env: str, physics: str) -> tuple:
    """The paper's env order, then other envs by name; the default physics before its variants."""
    known = list(PAPER_ENVS)
    return (known.index(env) if env in known else len(known), env, physics != DEFAULT_PHYSICS, physics)


def method_order(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def group_order(g: Group) -> tuple:
    return (*env_order(g.env, g.physics), *method_order(g.method), g.k, g.design != DEFAULT_DESIGN, g.design)


def grouped(runs: list[Run]) -> list[tuple[Group, list[Run]]]:
    """The runs by `group_key`, in the tables' order."""
    groups: dict[Group, list[Run]] = {}
    for run in runs:
        groups.setdefault(group_key(run), []).append(run)
    return sorted(groups.items(), key=lambda g: group_order(g[0]))


def env_label(env: str, physics: str = DEFAULT_PHYSICS, paper: bool = False) -> str:
    """`cartpole`, or `cartpole (original physics)`: another physics is another env to compare in."""
    name = PAPER_ENVS.get(env, env) if paper else env
    return name if physics == DEFAULT_PHYSICS else f"{name} ({physics} physics)"


def label(method: str, k: int, design: str = DEFAULT_DESIGN) -> str:
    """`mlp`, `rpl`, `multipolar (K=4)`, and the design when it is not the default: `multipolar (K=4, 4-high)`."""
    parts = [] if method in ("mlp", "rpl") else [f"K={k}"]
    if design != DEFAULT_DESIGN:
        parts.append(design)
    return f"{method} ({', '.join(parts)})" if parts else method


def group_label(g: Group) -> str:
    return f"{env_label(g.env, g.physics)} {label(g.method, g.k, g.design)}"


# ----------------------------------------------------------------------------------------------
# reading run folders


@dataclass(frozen=True)
class Skipped:
    """A folder that looks like a run but does not count. `reason` is shared by the folders skipped
    for the same reason (the report counts them together); `detail` is this folder's."""

    path: str
    reason: str
    detail: str = ""


class _Skip(Exception):
    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason)
        self.reason, self.detail = reason, detail


def load_runs(root: str | Path, skipped: list[Skipped] | None = None,
              duplicates: list[str] | None = None) -> list[Run]:
    """Every finished run under `root` whose files agree with its status.json.

    Reads each run's status.json and episodes.safetensors (one small file; episodes.csv where there
    is none). A folder holding any run file but not a counted run (unfinished `.partial-*` folders
    included) is appended to `skipped` with the reason. A run found twice (the same name: the same
    everything that determines it, e.g. a copied folder) counts once; the extra copies are listed in
    `duplicates`.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"runs folder {root} {'is not a folder' if root.exists() else 'does not exist'}")
    runs: list[Run] = []
    skips: list[Skipped] = []

    def unlistable(e: OSError) -> None:
        skips.append(Skipped(str(e.filename), "folder cannot be listed", e.strerror or str(e)))

    for dirpath, dirnames, filenames in os.walk(root, onerror=unlistable):  # os.walk: pathlib costs ~40 % more
        for d in sorted(d for d in dirnames if ".partial" in d):  # built in place until complete
            skips.append(_unfinished(os.path.join(dirpath, d)))
        dirnames[:] = sorted(d for d in dirnames if ".partial" not in d)
        files = RUN_FILES.intersection(filenames)
        if not files:
            continue
        try:
            runs.append(_read_run(dirpath, files))
        except _Skip as e:
            skips.append(Skipped(dirpath, e.reason, e.detail))
        except _UNREADABLE as e:
            skips.append(Skipped(dirpath, "unreadable run files", f"{type(e).__name__}: {e}"))
    if skipped is not None:
        skipped.extend(skips)
    if not runs:
        why = f" ({len(skips)} run folder(s) skipped: {', '.join(sorted({s.reason for s in skips}))})" if skips else ""
        raise UserError(f"no finished runs under {root}{why}")
    unique: dict[str, Run] = {}
    for run in runs:
        if run.name in unique:
            if duplicates is not None:
                duplicates.append(run.name)
        else:
            unique[run.name] = run
    return list(unique.values())


# what reading a damaged or foreign run folder's files may raise
_UNREADABLE = (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError, SafetensorError)


def counts(run_dir: str | Path) -> bool:
    """Whether `load_runs` counts this run folder: its files agree with its status.json."""
    try:
        _read_run(str(run_dir))
    except (_Skip, *_UNREADABLE):
        return False
    return True


def _unfinished(path: str) -> Skipped:
    """A `<name>.partial-*` folder: a run still training, or one that failed (its status says which)."""
    status = small_json(Path(path) / "status.json")
    status = status.get("status") if isinstance(status, dict) else None
    if status == "running" and owner_gone(Path(path)):  # killed: nothing is training it any more
        return Skipped(path, "unfinished (its process ended: `multipolar clean` removes it)")
    return Skipped(path, f"unfinished (status {status})" if isinstance(status, str) else "unfinished")


# what a run file may be: a regular file (a FIFO would block the read for good, /dev/zero never end) of at
# most this many bytes (a 100M-episode run's episodes.csv has ~2.5 GB; its JSON files a few KB)
MAX_RUN_FILE_BYTES = {"status.json": 1 << 20, "config.json": 16 << 20, "episodes.safetensors": 1 << 31,
                      "episodes.csv": 1 << 32}


def _check_files(run_dir: str, files: frozenset[str] | set[str]) -> None:
    for name in files:
        try:
            st = os.stat(os.path.join(run_dir, name))
        except OSError as e:
            raise _Skip(f"{name} cannot be read", e.strerror or str(e)) from None
        if not stat.S_ISREG(st.st_mode):
            raise _Skip(f"{name} is not a regular file")
        if st.st_size > MAX_RUN_FILE_BYTES[name]:
            raise _Skip(f"{name} has {st.st_size:,} bytes, more than the {MAX_RUN_FILE_BYTES[name]:,} a run's may have")


def _read_run(run_dir: str, files: frozenset[str] | set[str] | None = None) -> Run:
    """One run folder, checked against its status.json; `_Skip` (with the reason) if it does not count."""
    files = RUN_FILES.intersection(os.listdir(run_dir)) if files is None else files
    if "status.json" not in files:
        raise _Skip("no status.json")
    _check_files(run_dir, files)
    try:
        status = load_json(_read_small(f"{run_dir}/status.json"))
    except ValueError as e:
        raise _Skip("status.json is not valid JSON", str(e)) from None
    state = status.get("status") if isinstance(status, dict) else None
    if state != "done":
        error = status.get("error") if isinstance(status, dict) else None  # str() of a deep one would recurse
        raise _Skip(f"status {state}" if isinstance(state, str) else "status.json has no status",
                    error[:200] if isinstance(error, str) else "")
    if "config.json" not in files:
        raise _Skip("no config.json")
    n_episodes, steps = status.get("episodes"), status.get("timesteps")
    if not (_is_int(n_episodes) and _is_int(steps)):
        raise _Skip("status.json lacks the episode count or the trained steps")
    if "episodes.safetensors" in files:
        run, csv_bytes = _read_binary(run_dir)
        scored = "episodes.safetensors"
        if run.trained_steps is None:  # written before episode files recorded it
            run.trained_steps = steps
        if "episodes.csv" in files:  # the copy for people must not tell another story
            _check_copy(f"{run_dir}/episodes.csv", csv_bytes, n_episodes)
    elif "episodes.csv" in files:
        run, scored = _read_text(run_dir, steps), "episodes.csv"
    else:
        raise _Skip("no episodes file")
    _check_count(scored, len(run.timesteps), n_episodes)
    if run.trained_steps != steps:
        raise _Skip("trained steps disagree with status.json", f"{scored}: {run.trained_steps}, status.json: {steps}")
    t = run.timesteps
    if t.size and not (t[0] >= 0 and (t[1:] >= t[:-1]).all()):  # NaN fails every comparison
        raise _Skip("episode timesteps negative, NaN or out of order", scored)
    if t.size and t[-1] > steps:  # in time order, as written
        raise _Skip("episodes end after the trained steps", scored)
    run.returns = run.returns.astype(np.float64, copy=False)  # (a tampered file's may be integers)
    peak = float(np.abs(run.returns).max(initial=0.0))  # NaN if any is NaN; a sum could overflow to inf
    if not math.isfinite(peak):
        raise _Skip("non-finite episode returns", scored)
    if peak > MAX_ABS_RETURN:
        raise _Skip("episode returns beyond ±1e15", scored)
    return run


# bound on an episode's return, as on a zoo source's final_return: 1e308 is finite, but the means and
# bootstrap sums over it overflow (a numpy warning in the middle of the table, inf in a CI)
MAX_ABS_RETURN = 1e15


def _read_small(path: str) -> bytes:
    """A small file's bytes; os.read costs half of open().read() (status.json is read for every run)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        chunks = [os.read(fd, 1 << 16)]
        while len(chunks[-1]) == 1 << 16:
            chunks.append(os.read(fd, 1 << 16))
    finally:
        os.close(fd)
    return b"".join(chunks)


def _check_copy(path: str, expected_bytes: int | None, n_episodes: int) -> None:
    """episodes.csv beside the episodes.safetensors scored: its size as written (recorded since format 2),
    or, for older files, its rows counted."""
    if expected_bytes is not None:
        size = os.stat(path).st_size
        if size != expected_bytes:
            raise _Skip("episodes.csv is not the file written", f"{size} bytes, {expected_bytes} written")
        return
    rows = _csv_rows(path)
    if rows < 0:
        raise _Skip("episodes.csv damaged", "it ends inside a row (cut short?)")
    _check_count("episodes.csv", rows, n_episodes)


def _is_int(x: Any) -> bool:
    """A count: a non-negative int within int64 (JSON's ints have no bound; NumPy's arithmetic has)."""
    return isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2**63


def _check_count(file: str, found: int, expected: int) -> None:
    if found != expected:
        raise _Skip("episode count disagrees with status.json", f"{file}: {found}, status.json: {expected}")


def _checked(keys: dict[str, Any], file: str) -> dict[str, Any]:
    """`keys` as read from `file`, each of its type in `_KEYS` (None: not recorded, where older files
    may lack it). The one place they are checked: another type is damage, skipped with the key named,
    not a TypeError or OverflowError later in grouping or arithmetic."""
    for key, value in keys.items():
        kind = _KEYS[key]
        if value is None and key in _OPTIONAL:
            continue
        if not (_is_int(value) if kind is _COUNT else isinstance(value, str) and (value or kind is _TEXT)):
            raise _Skip("invalid run metadata", f"{file}: {key} is {described(value)}, expected {kind}")
        if isinstance(value, str) and not value.isprintable():  # an escape sequence would reach the terminal
            raise _Skip("invalid run metadata", f"{file}: {key} holds control characters")
    return keys


def _read_binary(run_dir: str) -> tuple[Run, int | None]:
    """The run from its episodes.safetensors, and the size its episodes.csv was written with."""
    with safe_open(f"{run_dir}/episodes.safetensors", framework="np") as f:
        meta = load_json(f.metadata()["multipolar"])
        t, r = f.get_tensor("timestep"), f.get_tensor("return")
    if not isinstance(meta, dict):
        raise TypeError("episodes.safetensors metadata is not a JSON object")
    if t.shape != r.shape or t.ndim != 1:
        raise ValueError(f"timestep {t.shape} and return {r.shape} columns differ")
    keys = _checked({key: meta.get(key) for key in _KEYS}, "episodes.safetensors")
    if keys["budget"] is None or "physics" not in meta:  # not in the metadata of older files: in config.json
        cfg = _read_config(run_dir)
        if keys["budget"] is None:
            keys.update(_checked({"budget": cfg.get("timesteps")}, "config.json"))
        if "physics" not in meta:
            keys.update(_checked({"physics": _physics(cfg), "design": _design(cfg)}, "config.json"))
    run = Run(name=keys["name"], env=keys["env"], method=keys["method"], k=keys["k"], seed=keys["seed"],
              target=keys["target"], timesteps=t, returns=r, trained_steps=keys["trained_steps"],
              budget=keys["budget"], config=keys["config"], physics=keys["physics"] or DEFAULT_PHYSICS,
              design=keys["design"] or DEFAULT_DESIGN)
    return run, keys["csv_bytes"]


def _read_config(run_dir: str) -> dict:
    with open(os.path.join(run_dir, "config.json"), "rb") as f:
        cfg = load_json(f.read())
    if not isinstance(cfg, dict):
        raise TypeError("config.json is not a JSON object")
    return cfg


def _physics(cfg: dict) -> Any:
    """The target's physics as config.json has it (None: the default), for `_checked`."""
    target = cfg.get("target")
    return target.get("physics") if isinstance(target, dict) else None


def _design(cfg: dict) -> Any:
    design = cfg.get("design")
    return design.get("name") if isinstance(design, dict) else design


def _read_text(run_dir: str, trained_steps: int) -> Run:
    """A run folder with episodes.csv only (e.g. from another tool): keys from config.json, steps from status.json."""
    from multipolar_cli.training.jobs import config_digest

    cfg = _read_config(run_dir)
    try:
        t, r = read_episodes(Path(run_dir) / "episodes.csv")
    except ValueError as e:
        raise _Skip("episodes.csv damaged", str(e)) from None
    target = cfg.get("target") if isinstance(cfg.get("target"), dict) else {}
    keys = _checked({"name": cfg.get("name"), "env": cfg.get("env"), "method": cfg.get("method"), "k": cfg.get("k"),
                     "seed": cfg.get("seed"), "target": target.get("id"),
                     "budget": cfg.get("timesteps", trained_steps), "physics": _physics(cfg), "design": _design(cfg)},
                    "config.json")
    return Run(name=keys["name"], env=keys["env"], method=keys["method"], k=keys["k"], seed=keys["seed"],
               target=keys["target"], timesteps=t, returns=r, trained_steps=trained_steps, budget=keys["budget"],
               config=config_digest(cfg), physics=keys["physics"] or DEFAULT_PHYSICS,
               design=keys["design"] or DEFAULT_DESIGN)


def read_episodes(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(timesteps, returns) from an episodes.csv; an empty file has no episodes.

    Strict, so that a cut file is not taken for a whole one: every row has every column, and the
    file ends with a newline (a row cut short does not). Read row by row into two float arrays: a
    file may have up to 4 GiB (MAX_RUN_FILE_BYTES), which as text and lists of strings would take
    tens of GiB.
    """
    with open(path, encoding="utf-8", newline="") as f:
        if f.seek(0, io.SEEK_END) == 0:
            return np.zeros(0), np.zeros(0)
        f.buffer.seek(-1, io.SEEK_END)
        if f.buffer.read(1) != b"\n":
            raise ValueError("it ends inside a row (cut short?)")
        f.seek(0)
        rows = csv.reader(f)
        try:
            header = next(rows, None)
            if header is None:  # emptied since its size was read
                raise ValueError("no header row")
            ti, ri = header.index("timestep"), header.index("return")
            columns = (array("d"), array("d"))
            for row in rows:
                if len(row) != len(header):
                    raise ValueError(f"a row without all {len(header)} columns")
                columns[0].append(float(row[ti]))
                columns[1].append(float(row[ri]))
        except csv.Error as e:  # e.g. a field over the csv module's limit: no episode row is that long
            raise ValueError(str(e)) from None
    return np.frombuffer(columns[0], np.float64), np.frombuffer(columns[1], np.float64)


def _csv_rows(path: str) -> int:
    """Data rows of an episodes.csv, counted without parsing it (-1 when it ends inside a row)."""
    rows, last = 0, b""
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):  # in chunks: it may have 4 GiB
            rows, last = rows + chunk.count(b"\n"), chunk
    if not last:
        return 0
    return rows - 1 if last.endswith(b"\n") else -1

