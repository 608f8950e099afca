"""One process at a time per run: a claim file beside the run folder.

Two commands given the same runs folder (the same sweep started on two machines that share it, or a
sweep resumed while the first one still runs) split the runs between them instead of training each
one twice. Before a run starts, its process creates `<runs>/.<name>.claim` holding its owner record,
as a hard link to a temp file written first: creating a name that exists fails, so of several
processes exactly one succeeds. It refreshes the file's mtime every HEARTBEAT_SECONDS while it holds
it. The others leave that run for later and train the next one; when
nothing else is left they wait until the holder ends (`wait_any`): the run is then complete (kept),
or its holder gave up (failed, stopped, killed), and they take it.

A claim is stale, and taken over, when its process has ended on this machine, or, for another host's
claim (whose processes we cannot see), when it was not refreshed for `fileio.CLAIM_STALE_SECONDS`.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
import threading
import time
import uuid
from collections.abc import Iterable
from pathlib import Path

from multipolar_cli.fileio import _umask, claim_holder, owner_record, small_json

HEARTBEAT_SECONDS = 30.0
NO_HARD_LINKS = frozenset({errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS})
TAKEOVER_SECONDS = 10.0
POLL_SECONDS = 1.0  # how often a waiting process looks at the claims it waits for (a stat each)


class RunBusy(Exception):
    """The run is being trained by another live process: try it again once that one has ended."""

    def __init__(self, name: str, holder: str):
        super().__init__(name, holder)  # (args: so that it crosses a process pool's pickling intact)
        self.name, self.holder = name, holder

    def __str__(self) -> str:
        return f"{self.name} is being trained by {self.holder}"


def claim_path(runs: str | os.PathLike, name: str) -> Path:
    return Path(runs) / f".{name}.claim"


def describe(rec: dict | None) -> str:
    if not rec or "pid" not in rec:
        return "another process"
    return f"pid {rec.get('pid')} on {rec.get('host')}"


def holder(runs: str | os.PathLike, name: str) -> str | None:
    """Who trains run `name` now ("pid 123 on host"), or None when no live process does."""
    rec = claim_holder(claim_path(runs, name))
    return None if rec is None else describe(rec)


class Claim:
    """A claim this process holds; `release` (or leaving the `with` block) removes it if it is still ours."""

    def __init__(self, path: Path, token: str):
        self.path, self.token = path, token
        _BEATER.add(self)

    def mine(self) -> bool:
        rec = small_json(self.path)
        return isinstance(rec, dict) and rec.get("token") == self.token

    def beat(self) -> None:
        if self.mine():  # (not a claim another process took over while this one was stopped)
            os.utime(self.path)

    def release(self) -> None:
        _BEATER.discard(self)
        try:
            if self.mine():
                self.path.unlink(missing_ok=True)
        except OSError:
            pass  # a folder that became read-only: the claim goes stale with its process

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def take(runs: str | os.PathLike, name: str) -> Claim | None:
    """Claim run `name` for this process; None if a live process holds it (or is taking it over)."""
    path = claim_path(runs, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    record = {**owner_record(), "token": token, "run": name}
    if _create(path, record):
        return Claim(path, token)
    if claim_holder(path) is not None:
        return None
    # a stale claim: taken over by one process at a time, the one that creates the takeover lock (so no
    # two of them remove each other's new claims); one left by a process killed inside this takes 10 s
    lock = path.with_name(f"{path.name}.takeover")
    if not _create(lock, record):
        try:
            if time.time() - lock.stat().st_mtime < TAKEOVER_SECONDS:
                return None
            lock.unlink()
        except FileNotFoundError:
            pass
        if not _create(lock, record):
            return None
    try:
        if claim_holder(path) is not None:  # (made by a process that came after the stale one's removal)
            return None
        path.unlink(missing_ok=True)
        return Claim(path, token) if _create(path, record) else None
    finally:
        lock.unlink(missing_ok=True)


def _create(path: Path, record: dict) -> bool:
    """Create `path` holding `record` unless it exists, in one step (a hard link to a temp file written
    first), so that no reader, and no kill, ever leaves it empty; False if it exists."""
    fd, tmp = tempfile.mkstemp(prefix=f"{path.name}.", suffix=".tmp", dir=path.parent)  # (fileio's temp names)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
        os.chmod(tmp, 0o644 & ~_umask())
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError as e:
            if e.errno not in NO_HARD_LINKS:
                raise
            try:  # a filesystem without hard links: O_EXCL, then the record (empty for a moment)
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "w") as f:
                json.dump(record, f)
        return True
    finally:
        Path(tmp).unlink(missing_ok=True)


def wait_any(where: Iterable[tuple[str | os.PathLike, str]], poll: float = POLL_SECONDS) -> None:
    """Return once any of the (runs, name) claims has no live holder (the run is complete, or free)."""
    where = list(where)
    while where and all(holder(runs, name) is not None for runs, name in where):
        time.sleep(poll)


class _Beater:
    """One daemon thread per process that refreshes every claim the process holds."""

    def __init__(self) -> None:
        self.claims: set[Claim] = set()
        self.lock = threading.Lock()
        self.thread: threading.Thread | None = None

    def add(self, claim: Claim) -> None:
        with self.lock:
            self.claims.add(claim)
            if self.thread is None or not self.thread.is_alive():
                self.thread = threading.Thread(target=self._run, name="multipolar-claims", daemon=True)
                self.thread.start()

    def discard(self, claim: Claim) -> None:
        with self.lock:
            self.claims.discard(claim)

    def _run(self) -> None:
        while True:
            time.sleep(HEARTBEAT_SECONDS)
            with self.lock:
                claims = list(self.claims)
            for c in claims:
                try:
                    c.beat()
                except OSError:
                    pass


_BEATER = _Beater()
