from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock

from multipolar_cli.training.runner import set_threads

set_threads(1)  # as every run of the tool: one torch and one BLAS thread (also for CLI subprocesses)


def run_cli(*args: str, cwd: Path | None = None, check: bool = False,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """The real console entry point in a fresh interpreter (exit codes, stdout/stderr as users see them);
    `env`: variables to set besides the inherited ones."""
    env = {**os.environ, "COLUMNS": "200", "PYTHONWARNINGS": "ignore", **(env or {})}
    proc = subprocess.run([sys.executable, "-m", "multipolar_cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"multipolar {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def tiny_zoo(tmp_path_factory) -> dict:
    """A small real zoo: CartPole sources on instances 0-3 and one Acrobot source, 1024 steps each.

    Built once per test session and shared by the pytest-xdist workers: the first worker to take the
    lock trains it, the others wait and read it (the zoo is only read by the tests)."""
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # a worker's basetemp is <session's basetemp>/popen-gwN
        shared = shared.parent
    root = shared / "tinyzoo"
    cp, ac, zoo = root / "cp.json", root / "ac.json", root / "zoo"
    with FileLock(str(shared / "tinyzoo.lock")):
        if not (root / "complete").is_file():
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir()
            run_cli("sample-envs", "cartpole", "-n", "6", "--seed", "3", "-o", str(cp), check=True)
            run_cli("sample-envs", "acrobot", "-n", "2", "--seed", "3", "-o", str(ac), check=True)
            run_cli("train-source", "--instances", str(cp), "--ids", "0-3", "--seeds", "1", "--timesteps", "1024",
                    "--zoo", str(zoo), check=True)
            run_cli("train-source", "--instances", str(ac), "--ids", "0", "--seeds", "1", "--timesteps", "1024",
                    "--zoo", str(zoo), "--set", "n_envs=4", "--set", "n_steps=64", "--set", "batch_size=64",
                    check=True)
            (root / "complete").write_text("")
    return {"root": root, "cartpole": cp, "acrobot": ac, "zoo": zoo,
            "sources": [f"cartpole-i{i}-s1" for i in range(4)], "acrobot_source": "acrobot-i0-s1"}
