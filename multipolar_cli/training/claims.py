"""One process at a time per run: a claim file beside the run folder.

Two commands given the same runs folder (the same sweep started on two machines that share it, or a
sweep resumed while the first one still runs) split the runs between them instead of training each
one twice. Before a run starts, its process creates `<runs>/.<name>.claim` holding its owner record,
as a hard link to a temp file written first: creating a name that exists fails, so of several
processes exactly one succeeds. It refreshes the file's mtime every HEARTBEAT_SECONDS while it holds
it. The others leave that run for later and train the next one; when nothing else is left they wait
until the holder ends (`wait_any`): the run is then complete (kept), or its holder gave up (failed,
stopped, killed), and they take it.

A claim is stale, and taken over, when its process has ended on this machine, or, for another host's
claim (whose processes we cannot see), when it was not refreshed for `fileio.CLAIM_STALE_SECONDS`.
Only a takeover, under the claim's `.takeover` lock, removes a claim (`remove_stale` for `clean`):
a clean-up that judged a claim stale and removed it later could remove the claim a takeover made
in between.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
import threading
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from multipolar_cli.errors import UserError
from multipolar_cli.fileio import _umask, claim_holder, owner_record, small_json

HEARTBEAT_SECONDS = 30.0
NO_HARD_LINKS = frozenset({errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS})
TAKEOVER_SECONDS = 10.0
POLL_SECONDS = 1.0  # how often a waiting process looks at the claims it waits for (a stat each)


class RunBusy(Exception):
    """The run is being trained by another live process: try it again once that one has ended.
    `seen`: its run folder then (`fingerprint`), so that `--overwrite` keeps what the holder makes."""

    def __init__(self, name: str, holder: str, seen: str = "none"):
        super().__init__(name, holder, seen)  # (args: so that it crosses a process pool's pickling intact)
        self.name, self.holder, self.seen = name, holder, seen

    def __str__(self) -> str:
        return f"{self.name} is being trained by {self.holder}"


def fingerprint(run_dir: str | os.PathLike) -> str:
    """Which complete run a folder holds now ("none": none): its status.json's inode and mtime."""
    try:
        st = (Path(run_dir) / "status.json").stat()
    except OSError:
        return "none"
    return f"{st.st_ino}:{st.st_mtime_ns}"


def claim_path(runs: str | os.PathLike, name: str) -> Path:
    return Path(runs) / f".{name}.claim"


def describe(rec: dict | None) -> str:
    if not rec or "pid" not in rec:
        return "another process"
    return f"pid {rec.get('pid')} on {rec.get('host')}"


def holder(runs: str | os.PathLike, name: str) -> str | None:
    """Who trains run `name` now ("pid 123 on host"), or None when no live process does."""
    path = claim_path(runs, name)
    rec = claim_holder(path)
    if rec is None and path.exists():  # stale: but one process may be taking it over just now
        rec = claim_holder(_lock_path(path), TAKEOVER_SECONDS)
    return None if rec is None else describe(rec)


def stale(root: str | os.PathLike) -> list[Path]:
    """The claims under `root` whose process is gone (`multipolar clean` lists them; `remove_stale`)."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and ".partial-" not in d]
        for f in filenames:
            p = Path(dirpath) / f
            rec = small_json(p) if f.startswith(".") and f.endswith(".claim") else None
            if isinstance(rec, dict) and {"token", "run"} <= rec.keys() and claim_holder(p) is None:
                found.append(p)
    return sorted(found)


def remove_stale(path: Path) -> bool:
    """Remove the claim file `path` if its process is gone, as a takeover would (under its lock). True
    once it is gone: removed here, or taken over (or being taken over) by another process meanwhile;
    False if it could not be removed (a folder we may not change)."""
    try:
        with _takeover(path, {**owner_record(), "token": uuid.uuid4().hex}) as locked:
            if locked and claim_holder(path) is None:
                path.unlink(missing_ok=True)
            return True
    except OSError:  # (a folder we may not change: `clean` says so)
        return False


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
    try:
        return _take(runs, name)
    except PermissionError as e:
        raise UserError(f"cannot claim run {name} in {runs} (the file that says which process trains it): "
                        f"{e.strerror}") from None


def _take(runs: str | os.PathLike, name: str) -> Claim | None:
    path = claim_path(runs, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    token = uuid.uuid4().hex
    record = {**owner_record(), "token": token, "run": name}
    if _create(path, record):
        return Claim(path, token)
    if claim_holder(path) is not None:
        return None
    # a stale claim: taken over by one process at a time, the one holding the takeover lock (so no two
    # of them remove each other's new claims)
    with _takeover(path, record) as locked:
        if not locked or claim_holder(path) is not None:  # (a claim made after the stale one's removal)
            return None
        path.unlink(missing_ok=True)
        return Claim(path, token) if _create(path, record) else None


def _lock_path(path: Path) -> Path:
    return path.with_name(f"{path.name}.takeover")


@contextmanager
def _takeover(path: Path, record: dict) -> Iterator[bool]:
    """The takeover lock of claim `path` (True if this process got it), released on leaving. A lock
    whose process is gone (killed inside a takeover; another host's after TAKEOVER_SECONDS) is broken
    by moving it aside, and put back if what was moved is not the lock that was judged. (POSIX has no
    compare-and-delete: three processes at a dead lock within the same moments can still both get
    it; the cost is a run trained twice, as before claims.)"""
    lock = _lock_path(path)
    got = _create(lock, record)
    if not got:
        judged = small_json(lock)
        if claim_holder(lock, TAKEOVER_SECONDS) is None:
            aside = lock.with_name(f"{lock.name}.{uuid.uuid4().hex[:8]}.tmp")  # (fileio's temp names: aged out)
            try:
                os.rename(lock, aside)
            except FileNotFoundError:
                pass
            else:
                if small_json(aside) != judged:  # a new lock, made after the judged one went: give it back
                    try:
                        os.link(aside, lock)
                    except FileExistsError:
                        pass
                aside.unlink(missing_ok=True)
            got = _create(lock, record)
    try:
        yield got
    finally:
        if got and small_json(lock) == record:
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
            # NFS: a link whose reply was lost is sent again and fails, though the first one made it
            return os.stat(tmp).st_nlink == 2 and small_json(path) == record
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
    """Return once any of the (runs, name) claims has no live holder (the run is complete, or free), or
    cannot be read: trying the run again then reports why, as that run's failure."""
    where = list(where)
    try:
        while where and all(holder(runs, name) is not None for runs, name in where):
            time.sleep(poll)
    except OSError:
        return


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
