"""kill -9 at random moments: stores stay consistent, report counts exactly the finished runs, a
rerun completes the rest, and workers never outlive their parent."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli


def _kills_its_worker(obs: np.ndarray) -> np.ndarray:
    """A source that acts in the CLI's own process (its check before training) and kills any worker
    process it runs in: a run that the OOM killer ends every time."""
    import multiprocessing

    if multiprocessing.parent_process() is not None:
        os.kill(os.getpid(), signal.SIGKILL)
    return (obs[:, 2] > 0).astype(np.int64)


def _killer():
    from gymnasium import spaces

    from multipolar_cli.zoo.controllers import Controller

    return Controller("killer", family="cartpole", act=_kills_its_worker, observation_shape=(4,),
                      action_space=spaces.Discrete(2))


KILLER = _killer()

TINY = ["--timesteps", "256", "--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64"]


def start(args: list[str], stderr=subprocess.DEVNULL) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen([sys.executable, "-m", "multipolar_cli", *args], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=stderr)


def gone(pgid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def finished(runs: Path) -> set[str]:
    """Run folders that say they are done, after checking they hold everything a run writes."""
    done = set()
    for d in runs.iterdir() if runs.is_dir() else ():
        if ".partial" in d.name or not d.is_dir():
            continue
        status = json.loads((d / "status.json").read_text())
        assert status["status"] == "done", d  # a final folder is never an unfinished one
        for f in ("config.json", "episodes.csv", "episodes.safetensors", "policy.safetensors"):
            assert (d / f).is_file(), f"{d.name} says done but has no {f}"
        done.add(d.name)
    return done


def counted(runs: Path) -> int:
    if not runs.is_dir():  # killed before the first run folder was made
        return 0
    proc = run_cli("report", str(runs), "--at", "256", "--format", "json", "--resamples", "100")
    if proc.returncode == 2 and "no finished runs" in proc.stderr:
        return 0
    assert proc.returncode == 0, proc.stderr
    return sum(r["n_runs"] for r in json.loads(proc.stdout))


@pytest.mark.parametrize("overwrite", [False, True], ids=["new", "overwrite"])
def test_sigkill_at_random_moments(tiny_zoo, tmp_path, overwrite):
    """Killed while runs are made into an empty folder, or while finished runs are replaced."""
    rng = np.random.default_rng(2026 + overwrite)
    runs = tmp_path / "runs"
    plan = ["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4,5", "--method", "mlp,multipolar",
            "--sources", "cartpole-i0-s1,cartpole-i1-s1", "--seed", "1,2", "--zoo", str(tiny_zoo["zoo"]),
            "--runs", str(runs), *TINY]
    if overwrite:
        run_cli(*plan, "-j", "2", check=True)
        assert len(finished(runs)) == 8
    kills = 0
    args = plan + (["--overwrite"] if overwrite else [])
    for i in range(9):
        jobs = ["-j", "2"] if i % 2 else ["-j", "1"]
        proc = start(args + jobs)
        time.sleep(float(rng.uniform(1.0, 9.0)))
        parent_only = jobs == ["-j", "2"] and i % 4 == 1  # the workers must notice on their own
        try:
            if parent_only:
                os.kill(proc.pid, signal.SIGKILL)
            else:
                os.killpg(proc.pid, signal.SIGKILL)
            kills += 1
        except ProcessLookupError:
            pass  # it finished first
        proc.wait()
        assert gone(proc.pid), "a worker outlived its killed parent"
        done = finished(runs)
        assert counted(runs) == len(done)
    assert kills >= 6
    run_cli(*plan, "-j", "2", check=True)  # the rerun completes the rest, keeping what finished
    assert len(finished(runs)) == 8 and counted(runs) == 8
    # a later run removes what the killed processes left behind; a set-up folder killed before its
    # owner record was written is the one thing left, to age out (`fileio.leftovers`)
    assert not [d for d in runs.iterdir() if ".partial" in d.name and not d.name.startswith(".")]
    assert not [d for d in runs.iterdir() if d.name.endswith(".tmp") and (d / "owner.json").exists()]


def test_sigterm_cleans_up_like_ctrl_c(tiny_zoo, tmp_path):
    runs, log = tmp_path / "runs", tmp_path / "stderr.txt"  # (a file: a full pipe would block the process)
    proc = start(["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4,5", "--method", "mlp",
                  "--seed", "1,2", "--runs", str(runs), "-j", "2", "--timesteps", "20000"], stderr=log.open("wb"))
    deadline = time.monotonic() + 120
    while not (runs.is_dir() and any(".partial" in d.name for d in runs.iterdir())):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGTERM)  # the parent alone, as a scheduler or `kill` does
    assert proc.wait(timeout=60) == 143
    assert log.read_text().splitlines()[-1] == (
        "terminated (unfinished runs were removed; finished ones are kept)")
    assert gone(proc.pid)
    assert not [d for d in runs.iterdir() if ".partial" in d.name]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_runs_folder_that_cannot_take_files_stops_every_run_in_one_line(tiny_zoo, tmp_path, jobs):
    # a path just short of PATH_MAX: the folder can be made, no run folder inside it can (ENAMETOOLONG); a
    # full disk (ENOSPC) or a read-only one (EROFS) stop the runs the same way
    runs = tmp_path
    while len(str(runs)) < 4096 - 40 - 201:
        runs = runs / ("d" * 200)
    runs = runs / ("d" * (4096 - 40 - len(str(runs)) - 1))
    runs.mkdir(parents=True)
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--method", "mlp",
                   "--seed", "1,2,3", "--runs", str(runs), "-j", jobs, *TINY)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: File name too long: "), proc.stderr
    assert "run(s) not finished: rerun the same command to resume once this is mended)" in lines[0]
    assert list(runs.iterdir()) == []


def test_a_killed_worker_restarts_the_unfinished_runs_in_a_new_pool(tiny_zoo, tmp_path):
    runs, log = tmp_path / "runs", tmp_path / "stderr.txt"
    proc = start(["transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--method", "mlp",
                  "--seed", "1,2,3,4", "--runs", str(runs), "-j", "2", "--timesteps", "8192",
                  "--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64"], stderr=log.open("wb"))
    deadline, victim = time.monotonic() + 120, None
    while victim is None:  # a worker (not the CLI) training a run: killed as the OOM killer would
        assert time.monotonic() < deadline and proc.poll() is None
        for d in runs.glob("*.partial-*") if runs.is_dir() else ():
            try:
                pid = json.loads((d / "owner.json").read_text())["pid"]
            except (OSError, ValueError, KeyError):
                continue
            if pid != proc.pid:
                victim = pid
        time.sleep(0.1)
    os.kill(victim, signal.SIGKILL)
    assert proc.wait(timeout=300) == 0, log.read_text()
    text = log.read_text()
    assert "unfinished run(s) in a new pool: a worker process died" in text
    assert "restarted cartpole-mlp" in text and "its worker (pid " in text  # the run that was killed, by name
    assert len(finished(runs)) == 4


def test_a_run_that_kills_its_worker_every_time_fails_alone(tiny_zoo, tmp_path):
    runs = tmp_path / "runs"
    proc = run_cli("transfer", "--instances", str(tiny_zoo["cartpole"]), "--target", "4", "--method", "mlp,multipolar",
                   "--sources", "py:tests.test_kill:KILLER", "--seed", "1,2", "--runs", str(runs), "-j", "2", *TINY)
    assert proc.returncode == 1, proc.stderr
    failed = [l for l in proc.stderr.splitlines() if l.startswith("failed ")]
    assert len(failed) == 2 and all("cartpole-multipolar" in l and "its worker process died 3 time(s) (killed, or "
                                    "out of memory): retries exhausted" in l for l in failed), proc.stderr
    assert sorted(d.split("-k0-")[0] for d in finished(runs)) == ["cartpole-mlp", "cartpole-mlp"]  # the others ran
