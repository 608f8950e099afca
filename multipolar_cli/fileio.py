"""Atomic file writes (a reader never sees a half-written file), and cleaning up after killed processes."""

from __future__ import annotations

import errno
import functools
import json
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from multipolar_cli.errors import UserError


def _umask() -> int:
    """The process's umask, read where Linux shows it (/proc/self/status, since 4.7): setting it to
    read it back would, for that moment, give files another thread creates the wrong mode."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call `write(tmp_path)` on a temp file beside `path`, then rename it into place."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file name", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            write(tmp_path)
        except Exception as e:
            # a writer that reports the OS's error in its own type (safetensors: "... (os error 28)"):
            # as the OSError it is, so a full disk reads the same whatever was being written
            code = re.search(r"\(os error (\d+)\)", str(e)) if not isinstance(e, OSError) else None
            if code is None:
                raise
            raise OSError(int(code[1]), os.strerror(int(code[1])), str(path)) from None
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp's 0600 would make zoo files private to their writer
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | os.PathLike, data: Any) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def check_output_dir(path: str | os.PathLike, option: str) -> None:
    """Fail before any work starts if `path` cannot be (or become) a folder we can write into."""
    existing = Path(path).absolute()
    try:
        while not existing.exists():  # exists() follows symlinks: a dangling one must not pass for "new"
            if existing.is_symlink():
                raise UserError(f"{option} {path}: {existing} is a symbolic link to nowhere (or a loop)")
            existing = existing.parent
    except OSError as e:  # e.g. a folder we may not look into
        raise UserError(f"{option} {path}: {e.strerror or e}") from None
    if not existing.is_dir():
        raise UserError(f"{option} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"{option} {path}: {existing} is not writable")


# ----------------------------------------------------------------------------------------------
# what a killed process leaves behind: `.partial-*` run folders and `.<name>.*.tmp` files

OWNER_FILE = "owner.json"
STALE_TMP_SECONDS = 3600  # a temp file this old is no write in progress


def owner_record() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(), "boot": _boot_id(), "start": _start_time(os.getpid()),
            "pidns": _pid_namespace()}


@functools.cache  # (a process stays in its pid namespace)
def _pid_namespace() -> str | None:
    """This process's pid namespace: containers on one machine may share its hostname and boot id, and
    not see each other's pids."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


def _here(owner: dict) -> bool:
    """An owner record of this machine (this boot or an earlier one), in a pid namespace this process sees."""
    return owner.get("host") == socket.gethostname() and owner.get("pidns", _pid_namespace()) == _pid_namespace()


def _start_time(pid: int) -> int | None:
    """When process `pid` started (clock ticks since boot): a pid reused by a later process has
    another, so a dead owner is not mistaken for whatever runs under its number now."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2:].split()[19])  # field 22; the name before ")" may hold spaces


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def load_json(data: bytes | str) -> Any:
    """json.loads, with nesting too deep to decode a ValueError like any other bad JSON (a damaged or
    hostile file, not a RecursionError traceback)."""
    try:
        return json.loads(data)
    except RecursionError:
        raise ValueError("JSON nested too deeply") from None


def small_json(path: Path) -> Any:
    """A small regular file's JSON, else None: a FIFO (reading would block for good), a folder or a
    huge file under a name we write is not ours."""
    try:
        if not path.is_file() or path.stat().st_size > 1 << 20:
            return None
        return load_json(path.read_text())
    except (OSError, ValueError):
        return None


def owner_gone(folder: Path) -> bool:
    """True when the process that made `folder` (its owner.json) has ended on this machine."""
    return record_gone(small_json(folder / OWNER_FILE))


def record_gone(owner: Any) -> bool:
    """True when the process an owner record (`owner_record`) names has ended on this machine; False
    while it runs, and for a record of another host or none we can read."""
    if not isinstance(owner, dict):
        return False  # made elsewhere or by an older version: only `multipolar clean` decides
    if not _here(owner):
        return False
    pid = owner.get("pid", 0)
    if not isinstance(pid, int) or isinstance(pid, bool) or not 0 < pid < 2**31:
        return False
    if owner.get("boot") != _boot_id() or not _alive(pid):
        return True
    return owner.get("start") is not None and _start_time(pid) not in (None, owner["start"])


CLAIM_STALE_SECONDS = 300.0  # another host's claim not refreshed for this long: its process is gone


def claim_holder(path: Path, stale_after: float = CLAIM_STALE_SECONDS) -> dict | None:
    """The owner record of a live claim file (`training.claims`; {} if unreadable), or None when there is
    none or its process is gone: ended on this machine, or, on another host (whose processes we cannot
    see), not refreshed for `stale_after` seconds."""
    try:
        mtime = path.stat().st_mtime
    except OSError as e:
        if e.errno in (errno.ENOENT, errno.ESTALE):  # (ESTALE: replaced on an NFS server meanwhile)
            return None
        raise
    rec = small_json(path)
    rec = rec if isinstance(rec, dict) else {}
    if _here(rec) and rec.get("boot") == _boot_id():  # (a twin machine of the same hostname has another boot id)
        return None if record_gone(rec) else rec
    return rec if time.time() - mtime < stale_after else None


# the names fileio gives temp files and staging folders (tempfile's 8 random characters) and that run
# folders take while unfinished or being replaced: `clean` touches nothing else
_TEMP_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")
_PARTIAL_NAME = re.compile(r"\.partial-(replaced-)?[0-9a-f]{8}$")


def leftovers(root: Path, failed_too: bool = True) -> list[Path]:
    """Under `root`: `.partial-*` folders whose process ended (and, with `failed_too`, failed runs kept
    for inspection), and temp files of interrupted atomic writes older than an hour. (Not run claims:
    `training.claims.stale` lists those, and only a takeover may remove one.)"""
    found: list[Path] = []
    if not root.is_dir():
        return found
    now = time.time()
    for dirpath, dirnames, filenames in os.walk(root):
        for d in list(dirnames):
            p = Path(dirpath) / d
            if d.startswith("."):  # other tools' hidden folders (.git, .venv, caches) are not ours to walk
                dirnames.remove(d)
                # a `.partial-*` folder still being set up
                if _TEMP_NAME.fullmatch(d) and (owner_gone(p) or _older_than(p, now, STALE_TMP_SECONDS)):
                    found.append(p)
                continue
            if not _PARTIAL_NAME.search(d):
                continue
            dirnames.remove(d)  # nothing inside a partial folder is looked at on its own
            # a failed run is kept for inspection whether or not its process has ended
            failed = _status(p) == "failed"
            if "partial-replaced-" in d or (failed_too if failed else owner_gone(p)):
                found.append(p)
        for f in filenames:
            p = Path(dirpath) / f
            if _TEMP_NAME.fullmatch(f) and _older_than(p, now, STALE_TMP_SECONDS):
                found.append(p)
    return sorted(found)


def unjudged(root: Path) -> list[Path]:
    """Unfinished `.partial-*` run folders under `root` that `leftovers` leaves because this machine
    cannot tell their process ended: no owner record (an older version made it), or another host's."""
    found: list[Path] = []
    for dirpath, dirnames, _ in os.walk(root) if root.is_dir() else ():
        for d in list(dirnames):
            if d.startswith(".") or _PARTIAL_NAME.search(d):
                dirnames.remove(d)
            p = Path(dirpath) / d
            if d.startswith(".") or not _PARTIAL_NAME.search(d) or "partial-replaced-" in d or _status(p) == "failed":
                continue
            owner = small_json(p / OWNER_FILE)
            if not isinstance(owner, dict) or not _here(owner):
                found.append(p)
    return sorted(found)


def failed_attempts(runs: Path, name: str, keep: Path | None = None) -> list[Path]:
    """The failed attempts at run `name` kept in `runs` (`<name>.partial-*`, status "failed"), but `keep`.

    Once a later attempt has finished, or failed in turn, they are of no more use: their status is
    written last, so no process writes into them any more."""
    found = []
    try:
        entries = os.listdir(runs)
    except OSError:
        return found
    for d in entries:
        p = runs / d
        if (d.startswith(name) and _PARTIAL_NAME.fullmatch(d[len(name):]) and "partial-replaced-" not in d
                and p != keep and _status(p) == "failed"):
            found.append(p)
    return sorted(found)


def _older_than(p: Path, now: float, seconds: float) -> bool:
    try:
        return now - p.stat().st_mtime > seconds
    except OSError:
        return False


def make_owned_dir(path: Path) -> Path:
    """Create the folder `path` already holding owner.json: it is set up under a hidden temp name and
    renamed into place, so a kill at any moment never leaves a `path` whose owner cannot be told."""
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        atomic_write_json(staging / OWNER_FILE, owner_record())
        # as any folder the user makes (mkdtemp's is 0700), keeping a setgid inherited from a shared parent
        os.chmod(staging, (staging.stat().st_mode & 0o7000) | (0o777 & ~_umask()))
        os.rename(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


def _status(folder: Path) -> str | None:
    status = small_json(folder / "status.json")
    return status.get("status") if isinstance(status, dict) else None


def remove(paths: list[Path]) -> list[Path]:
    """Remove each path (a symlink itself, never its target); returns those still there after."""
    for p in paths:
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        except OSError:
            pass
    return [p for p in paths if p.exists() or p.is_symlink()]
