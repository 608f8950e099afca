"""Two commands training into one runs folder split its runs (`training.claims`): each run is trained
once, a run another live process trains is waited for, and one whose process is gone is taken over."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from multipolar_cli.fileio import CLAIM_STALE_SECONDS, leftovers
from multipolar_cli.training import claims
from tests.conftest import run_cli

TINY = ["--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64"]

# a process that claims run argv[2] in folder argv[1], says so, and, once file argv[3] exists, releases
# the claim ("release") or ends without releasing it, as a killed process would ("die")
HOLDER = """
import os, sys, time, pathlib
from multipolar_cli.training import claims
c = claims.take(sys.argv[1], sys.argv[2])
print("held" if c is not None else "busy", flush=True)
while not pathlib.Path(sys.argv[3]).exists():
    time.sleep(0.05)
if sys.argv[4] == "release":
    c.release()
os._exit(0)
"""

# racers for run argv[2] in argv[1]: each says it is ready, claims the run once file argv[3] exists,
# says whether it got it, and holds it until file argv[4] exists
RACER = """
import os, sys, time, pathlib
from multipolar_cli.training import claims
print("ready", flush=True)
while not pathlib.Path(sys.argv[3]).exists():
    time.sleep(0.005)
c = claims.take(sys.argv[1], sys.argv[2])
print("won" if c is not None else "lost", flush=True)
while not pathlib.Path(sys.argv[4]).exists():
    time.sleep(0.05)
os._exit(0)
"""


def hold(runs: Path, name: str, signal_file: Path, mode: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(runs), name, str(signal_file), mode],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def transfer(tiny_zoo: dict, runs: Path, seeds: str, jobs: str = "1", timesteps: int = 256) -> list[str]:
    return ["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--method", "mlp",
            "--seed", seeds, "--runs", str(runs), "--timesteps", str(timesteps), "-j", jobs, *TINY]


def names(tiny_zoo: dict, runs: Path, seeds: str, timesteps: int = 256) -> list[str]:
    """`transfer`'s run names, in order (it has no --dry-run: a sweep's of the same mlp runs)."""
    out = run_cli("sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4", "--methods", "mlp",
                  "--seeds", seeds, "--runs", str(runs), "--timesteps", str(timesteps), "--dry-run", *TINY,
                  check=True).stdout
    return [line.split("\t")[0] for line in out.splitlines() if line]


def outcome_lines(text: str) -> dict[str, list[str]]:
    found: dict[str, list[str]] = {"done": [], "kept": [], "waiting": []}
    for line in text.splitlines():
        m = re.match(r"(done|kept|waiting) (\S+?)[: ]", line)
        if m:
            found[m.group(1)].append(m.group(2))
    return found


def complete(runs: Path) -> set[str]:
    return {d.name for d in runs.iterdir() if d.is_dir() and ".partial" not in d.name
            and json.loads((d / "status.json").read_text())["status"] == "done"} if runs.is_dir() else set()


def wait_for(predicate, timeout: float = 120.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        assert proc is None or proc.poll() is None, "the command ended early"
        time.sleep(0.05)


def test_two_commands_into_one_runs_folder_train_each_run_once(tiny_zoo, tmp_path):
    runs, log_a, log_b = tmp_path / "runs", tmp_path / "a.txt", tmp_path / "b.txt"
    env = {**os.environ, "COLUMNS": "300", "PYTHONWARNINGS": "ignore"}
    args = [sys.executable, "-m", "multipolar_cli", *transfer(tiny_zoo, runs, "1,2,3,4", timesteps=4096)]
    first = subprocess.Popen(args, env=env,
                             stdout=subprocess.DEVNULL, stderr=log_a.open("w"))
    # the second (a pool of two workers) starts once the first is training (holds a claim): they overlap
    wait_for(lambda: runs.is_dir() and any(runs.glob(".*.claim")), proc=first)
    other = subprocess.Popen([*args, "-j", "2"], env=env,
                             stdout=subprocess.DEVNULL, stderr=log_b.open("w"))
    assert first.wait(timeout=300) == 0, log_a.read_text()
    assert other.wait(timeout=300) == 0, log_b.read_text()
    a, b = outcome_lines(log_a.read_text()), outcome_lines(log_b.read_text())
    trained = a["done"] + b["done"]
    assert len(complete(runs)) == 4
    assert sorted(trained) == sorted(complete(runs)), (a, b)  # each run trained once, by one of them
    assert a["done"] and b["done"], (a, b)  # both did some of the work
    assert set(a["kept"]) <= set(b["done"]) and set(b["kept"]) <= set(a["done"])
    assert not list(runs.glob(".*claim*"))  # released, every one
    assert "restarted" not in log_a.read_text() + log_b.read_text()  # a run left to the other is no restart


def test_a_run_a_live_process_holds_is_waited_for_and_taken_if_it_stops(tiny_zoo, tmp_path):
    runs, log, release = tmp_path / "runs", tmp_path / "log.txt", tmp_path / "release"
    first, second = names(tiny_zoo, runs, "1,2")
    holder = hold(runs, first, release, "release")
    env = {**os.environ, "COLUMNS": "300", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen([sys.executable, "-m", "multipolar_cli", *transfer(tiny_zoo, runs, "1,2")], env=env,
                            stdout=subprocess.DEVNULL, stderr=log.open("w"))
    # it trains the free run and waits for the held one
    wait_for(lambda: second in complete(runs) and f"waiting {first}" in log.read_text(), proc=proc)
    time.sleep(1.5)
    assert proc.poll() is None and first not in complete(runs)
    assert f"pid {holder.pid} on {socket.gethostname()} is training it" in log.read_text()
    release.touch()  # the holder stops without finishing the run: this command takes it
    holder.wait(timeout=30)
    assert proc.wait(timeout=120) == 0, log.read_text()
    assert outcome_lines(log.read_text())["done"] == [second, first]
    assert complete(runs) == {first, second} and not list(runs.glob(".*claim*"))


def test_claims_of_ended_processes_are_stale_and_cleaned_up(tiny_zoo, tmp_path):
    runs, release = tmp_path / "runs", tmp_path / "release"
    (name,) = names(tiny_zoo, runs, "1")
    release.touch()
    dead = hold(runs, name, release, "die")  # ends without releasing: as if killed
    dead.wait(timeout=30)
    claim = claims.claim_path(runs, name)
    assert claim.is_file() and claims.holder(runs, name) is None
    assert claims.stale(runs) == [claim]  # `multipolar clean` removes it
    assert claim not in leftovers(runs)  # (not the clean-up before a command: only a takeover removes one)
    # another host's claim: live while refreshed, stale once older than CLAIM_STALE_SECONDS
    away = claims.claim_path(runs, "away")
    away.write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "boot": "x", "start": 1, "token": "t",
                                "run": "away"}))
    assert claims.holder(runs, "away") == "pid 1 on elsewhere.example"
    assert away not in claims.stale(runs)
    # a twin machine of our hostname (a cloned VM, a container's fixed --hostname): its own boot id
    twin = claims.claim_path(runs, "twin")
    twin.write_text(json.dumps({**json.loads(claim.read_text()), "boot": "another boot", "run": "twin"}))
    assert claims.holder(runs, "twin") is not None and twin not in claims.stale(runs)
    old = time.time() - CLAIM_STALE_SECONDS - 5
    for f in (away, twin):
        os.utime(f, (old, old))
    assert claims.holder(runs, "away") is None and away in claims.stale(runs) and twin in claims.stale(runs)
    proc = run_cli("clean", str(runs))
    assert proc.returncode == 0, proc.stderr
    assert not claim.exists() and not away.exists() and not twin.exists()
    # and the run is free: the next command trains it
    proc = run_cli(*transfer(tiny_zoo, runs, "1"))
    assert proc.returncode == 0, proc.stderr
    assert outcome_lines(proc.stderr)["done"] == [name] and "waiting" not in proc.stderr


def test_of_processes_racing_for_one_claim_exactly_one_wins(tmp_path):
    runs, go, end = tmp_path / "runs", tmp_path / "go", tmp_path / "end"
    runs.mkdir()
    for stale in (False, True):  # a free run, then one whose claim a dead process left
        if stale:
            release = tmp_path / "release"
            release.touch()
            hold(runs, "r", release, "die").wait(timeout=30)
            assert claims.claim_path(runs, "r").is_file()
        go.unlink(missing_ok=True)
        end.unlink(missing_ok=True)
        racers = [subprocess.Popen([sys.executable, "-c", RACER, str(runs), "r", str(go), str(end)],
                                   stdout=subprocess.PIPE, text=True) for _ in range(6)]
        assert [p.stdout.readline().strip() for p in racers] == ["ready"] * 6
        go.touch()
        results = sorted(p.stdout.readline().strip() for p in racers)
        end.touch()
        for p in racers:
            p.wait(timeout=30)
        assert results == ["lost"] * 5 + ["won"], results
        claims.claim_path(runs, "r").unlink(missing_ok=True)  # (the winner ended without releasing)
        assert not [f for f in runs.iterdir() if f.name != ".r.claim"]  # no lock or temp file left


def test_a_takeover_lock_is_respected_while_its_process_lives_and_broken_after(tmp_path):
    release = tmp_path / "release"
    dead = hold(tmp_path, "r", release, "die")  # a stale claim
    release.touch()
    dead.wait(timeout=30)
    claim = claims.claim_path(tmp_path, "r")
    lock = claim.with_name(claim.name + ".takeover")
    release.unlink()
    taker = hold(tmp_path, "other", release, "release")  # a live process, taking "r" over just now
    lock.write_text(json.dumps({**json.loads(claim.read_text()), "pid": taker.pid, "token": "x",
                                "start": json.loads(claims.claim_path(tmp_path, "other").read_text())["start"]}))
    assert claims.take(tmp_path, "r") is None
    assert claims.holder(tmp_path, "r") == f"pid {taker.pid} on {socket.gethostname()}"  # busy, not free
    release.touch()
    taker.wait(timeout=30)  # ended inside its takeover: its lock is broken, the claim taken
    assert claims.holder(tmp_path, "r") is None
    mine = claims.take(tmp_path, "r")
    assert mine is not None and json.loads(claim.read_text())["pid"] == os.getpid() and not lock.exists()
    mine.release()
    # a live process's lock with no claim beside it (its takeover is over): the run is free
    release.unlink()
    taker = hold(tmp_path, "other2", release, "release")
    lock.write_text(json.dumps({**json.loads(claims.claim_path(tmp_path, "other2").read_text()), "token": "y"}))
    assert not claim.exists() and claims.holder(tmp_path, "r") is None
    mine = claims.take(tmp_path, "r")
    assert mine is not None
    mine.release()
    release.touch()
    taker.wait(timeout=30)


def test_a_claim_is_released_only_by_its_own_holder(tmp_path):
    mine = claims.take(tmp_path, "r")
    assert mine is not None and claims.take(tmp_path, "r") is None  # this process holds it: live
    path = claims.claim_path(tmp_path, "r")
    record = json.loads(path.read_text())
    assert record["pid"] == os.getpid() and record["run"] == "r"
    path.write_text(json.dumps({**record, "token": "someone else's"}))  # taken over while we were stopped
    mine.release()
    assert path.is_file()  # not ours any more: left alone


def test_overwrite_keeps_what_the_holder_made_and_retrains_what_it_did_not(tiny_zoo, tmp_path):
    runs, log, release = tmp_path / "runs", tmp_path / "log.txt", tmp_path / "release"
    first, second = names(tiny_zoo, runs, "1,2")
    run_cli(*transfer(tiny_zoo, runs, "1,2"), check=True)
    env = {**os.environ, "COLUMNS": "300", "PYTHONWARNINGS": "ignore"}
    for holder_makes_it in (True, False):
        before = {n: claims.fingerprint(runs / n) for n in (first, second)}
        holder = hold(runs, first, release, "release")
        proc = subprocess.Popen([sys.executable, "-m", "multipolar_cli", *transfer(tiny_zoo, runs, "1,2"),
                                 "--overwrite"], env=env, stdout=subprocess.DEVNULL, stderr=log.open("w"))
        wait_for(lambda: claims.fingerprint(runs / second) != before[second]
                 and f"waiting {first}" in log.read_text(), proc=proc)
        if holder_makes_it:  # the holder's fresh run lands: a new folder in its place
            os.rename(runs / first, tmp_path / "old")
            shutil.copytree(tmp_path / "old", runs / first)
            shutil.rmtree(tmp_path / "old")
        made = claims.fingerprint(runs / first)
        release.touch()
        holder.wait(timeout=30)
        release.unlink()
        assert proc.wait(timeout=120) == 0, log.read_text()
        lines = outcome_lines(log.read_text())
        if holder_makes_it:  # kept, not trained a second time
            assert lines["done"] == [second] and lines["kept"] == [first], lines
            assert claims.fingerprint(runs / first) == made
        else:  # the holder stopped without it: overwritten here, as asked
            assert lines["done"] == [second, first], lines
            assert claims.fingerprint(runs / first) not in (made, before[first])
