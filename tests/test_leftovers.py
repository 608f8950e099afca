"""What killed processes leave behind is told from work in progress: by owner (pid, its start time,
host, boot) for run folders, by age for an ownerless temp file or folder; `clean` removes exactly that."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multipolar_cli.fileio import OWNER_FILE, STALE_TMP_SECONDS, leftovers, make_owned_dir, owner_record
from tests.conftest import run_cli


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def owned(folder: Path, **changes) -> Path:
    folder.mkdir(parents=True)
    (folder / OWNER_FILE).write_text(json.dumps({**owner_record(), **changes}))
    return folder


def age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_only_folders_of_ended_owners_and_stale_temp_files_are_leftovers(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = owned(tmp_path / "a.partial-00000001")  # this process: still being written
        dead = owned(tmp_path / "b.partial-00000002", pid=dead_pid())
        # the owner's pid now belongs to another process (numbers wrap): its start time tells them apart
        reused = owned(tmp_path / "c.partial-00000003", pid=sleeper.pid)
        other_boot = owned(tmp_path / "d.partial-00000004", boot="another-boot")
        other_host = owned(tmp_path / "e.partial-00000005", pid=dead_pid(), host="elsewhere")  # not ours to judge
        ownerless = tmp_path / "f.partial-00000006"
        ownerless.mkdir()  # no owner record (an older version made it): never removed on a guess
        replaced = tmp_path / "g.partial-replaced-00000007"
        replaced.mkdir()  # an old run renamed away to be replaced: never anyone's work in progress
        failed = owned(tmp_path / "h.partial-00000008")
        (failed / "status.json").write_text(json.dumps({"status": "failed"}))
        # a failed run of a command that has ended: kept for inspection too, unless asked (it was removed
        # as a killed process's folder, with --keep-failed and by the next transfer into the folder)
        failed_ended = owned(tmp_path / "n.partial-00000010", pid=dead_pid())
        (failed_ended / "status.json").write_text(json.dumps({"status": "failed"}))
        # set-up folders of `make_owned_dir` (hidden, .tmp): by owner when they have one, else by age
        setup_dead = owned(tmp_path / ".i.partial-00000009.abcdefgh.tmp", pid=dead_pid())
        setup_young = tmp_path / ".j.partial-0000000a.abcdefgi.tmp"
        setup_young.mkdir()
        setup_old = tmp_path / ".k.partial-0000000b.abcdefgj.tmp"
        setup_old.mkdir()
        age(setup_old, STALE_TMP_SECONDS + 60)
        tmp_young = tmp_path / ".x.json.12345678.tmp"
        tmp_young.write_text("{")
        tmp_old = tmp_path / ".y.json.456_789a.tmp"
        tmp_old.write_text("{")
        age(tmp_old, STALE_TMP_SECONDS + 60)
        # not ours: other tools' hidden folders, temp-like names fileio never makes, FIFOs under our names
        # (reading one would block clean for good)
        foreign = [tmp_path / ".git" / ".index.abcdefgh.tmp", tmp_path / ".venv" / "x.partial-0000000e",
                   tmp_path / ".z.tmp", tmp_path / "notes.partial-draft"]
        for p in foreign:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.mkdir() if "partial" in p.name else p.write_text("{")
            age(p, STALE_TMP_SECONDS + 60)
        (foreign[1] / "status.json").write_text(json.dumps({"status": "failed"}))
        fifo = owned(tmp_path / "m.partial-0000000f")
        (fifo / "owner.json").unlink()
        os.mkfifo(fifo / "owner.json")
        os.mkfifo(fifo / "status.json")
        # with the sleeper's real start time it is the sleeper's folder, alive
        rec = {**owner_record(), "pid": sleeper.pid}
        rec["start"] = int(Path(f"/proc/{sleeper.pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
        sleepers = owned(tmp_path / "l.partial-0000000c", **rec)

        gone = {dead, reused, other_boot, replaced, setup_dead, setup_old, tmp_old}
        assert set(leftovers(tmp_path, failed_too=False)) == gone
        assert set(leftovers(tmp_path, failed_too=True)) == gone | {failed, failed_ended}
        assert live.exists() and other_host.exists() and ownerless.exists() and sleepers.exists()

        proc = run_cli("clean", str(tmp_path), "--keep-failed")
        assert proc.returncode == 0, proc.stderr
        assert f"removed {len(gone)} leftover(s)" in proc.stderr
        # what it keeps because it cannot tell, it says (another host's, no owner record, a FIFO for one)
        assert "kept 3 unfinished run folder(s) whose process this machine cannot tell has ended" in proc.stderr
        assert not any(p.exists() for p in gone)
        assert {p.name for p in tmp_path.iterdir()} == {p.name for p in (
            live, other_host, ownerless, failed, failed_ended, setup_young, tmp_young, sleepers, fifo, *foreign)} - {".index.abcdefgh.tmp",
            "x.partial-0000000e"} | {".git", ".venv"}
        assert all(p.exists() for p in foreign)
    finally:
        sleeper.kill()
        sleeper.wait()


def test_an_owned_folder_appears_with_its_owner_or_not_at_all(tmp_path):
    folder = make_owned_dir(tmp_path / "runs" / "r.partial-0000000d")
    assert [p.name for p in folder.iterdir()] == [OWNER_FILE]
    assert json.loads((folder / OWNER_FILE).read_text())["pid"] == os.getpid()
    assert [p.name for p in folder.parent.iterdir()] == [folder.name]  # no set-up folder left beside it
    assert leftovers(folder.parent) == []
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o2775)  # a group's runs folder: what is made in it keeps the group
    mask = os.umask(0o027)
    try:  # the user's umask, as for the files in it (not mkdtemp's 0700)
        assert (make_owned_dir(tmp_path / "runs" / "s").stat().st_mode & 0o7777) == 0o750
        assert (make_owned_dir(shared / "s").stat().st_mode & 0o7777) == 0o2750
    finally:
        os.umask(mask)


def test_upgrade_and_clean_pass_over_fifos_under_our_file_names(tmp_path):
    """Opening a FIFO blocks until someone writes to it: `upgrade` and `clean` read regular files only."""
    import subprocess
    import sys

    os.mkfifo(tmp_path / "x.safetensors")
    run = tmp_path / "r.partial-00000010"
    run.mkdir()
    os.mkfifo(run / "status.json")
    os.mkfifo(run / "owner.json")
    for args in (["upgrade", str(tmp_path)], ["clean", str(tmp_path), "--dry-run"]):
        proc = subprocess.run([sys.executable, "-m", "multipolar_cli", *args], capture_output=True, text=True,
                              timeout=120, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        assert proc.returncode == 0, proc.stderr
    assert "0 file(s) upgraded" in subprocess.run([sys.executable, "-m", "multipolar_cli", "upgrade", str(tmp_path)],
                                                 capture_output=True, text=True, timeout=120).stderr


def _unremovable(folder: Path):
    """Make `folder` impossible to remove for this process, for real: an immutable file inside it as root
    (who can remove anything else), a read-only folder otherwise. Returns the undo, or None if neither works."""
    inner = folder / "kept"
    inner.write_text("x")
    if os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(inner)], capture_output=True).returncode != 0:
            return None
        return lambda: subprocess.run(["chattr", "-i", str(inner)], check=True)
    folder.chmod(0o500)
    return lambda: folder.chmod(0o700)


def test_clean_names_what_it_could_not_remove_and_exits_1(tmp_path):
    stuck = owned(tmp_path / "a.partial-00000011", pid=dead_pid())
    dead = owned(tmp_path / "b.partial-00000012", pid=dead_pid())
    undo = _unremovable(stuck)
    if undo is None:
        pytest.skip("no way to make a folder unremovable here (chattr refused)")
    try:
        proc = run_cli("clean", str(tmp_path))
        assert proc.returncode == 1, proc.stderr
        assert f"could not remove {stuck}" in proc.stderr and "removed 1 leftover(s)" in proc.stderr, proc.stderr
        assert stuck.exists() and not dead.exists()
    finally:
        undo()


def test_report_says_a_killed_runs_folder_is_not_training_any_more(tmp_path):
    from multipolar_cli.report.runs import load_runs
    from tests.report_helpers import write_run

    write_run(tmp_path, "done", [(100, 0, 1.0, 10)], trained_steps=100)
    for name, pid in (("killed.partial-00000001", dead_pid()), ("live.partial-00000002", os.getpid())):
        d = owned(tmp_path / name, pid=pid)
        (d / "status.json").write_text(json.dumps({"status": "running"}))
    skipped = []
    load_runs(tmp_path, skipped)
    assert {Path(s.path).name: s.reason for s in skipped} == {
        "killed.partial-00000001": "unfinished (its process ended: `multipolar clean` removes it)",
        "live.partial-00000002": "unfinished (status running)"}
