"""`--backend ray`: the same runs as the local pool, resumable, failures reported per run, and a worker
killed mid-run retried so that every run ends up exactly once. One real local Ray instance
(`ray.init(num_cpus=2)`) serves the whole module; CLI calls connect to it with --address."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
import ray
from rich.console import Console
from safetensors import safe_open
from safetensors.numpy import load_file

from multipolar_cli.envs import get_family
from multipolar_cli.envs.instances import read
from multipolar_cli.training import ray_backend
from multipolar_cli.training.config import resolve
from multipolar_cli.training.jobs import make_transfer_job
from multipolar_cli.zoo.refs import resolve_all
from multipolar_cli.zoo.store import Zoo
from tests.conftest import run_cli

pytestmark = pytest.mark.xdist_group("test_ray_backend")  # on one xdist worker: the module's local Ray instance, made once

TINY = ["--set", "n_envs=2", "--set", "n_steps=64", "--set", "batch_size=64"]
SCRATCH = Path(tempfile.gettempdir()) / "multipolar-ray"  # where tasks train (ray_backend._scratch)


@pytest.fixture(scope="module")
def cluster() -> str:
    """A local Ray instance for the module; its address for the CLI's --address."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def sweep_args(tiny_zoo: dict, runs: Path, timesteps: int = 256, seeds: str = "1") -> list[str]:
    # the pool holds a Python controller: the workers re-import it from its pinned reference
    return ["sweep", "--instances", str(tiny_zoo["cartpole"]), "--targets", "4", "--methods", "mlp,multipolar",
            "--k", "3", "--source-sets", "1", "--seeds", seeds, "--zoo", str(tiny_zoo["zoo"]),
            "--pool", "cartpole-i0-s1,cartpole-i1-s1,py:tests.test_refs:FALLING",
            "--timesteps", str(timesteps), "--runs", str(runs), *TINY]


def run_folders(runs: Path) -> list[str]:
    names = sorted(d.name for d in runs.iterdir())
    assert not [n for n in names if ".partial" in n], names  # nothing unfinished left behind
    return names


def same_run(a: Path, b: Path) -> None:
    """Bit-identical training: episodes, θ_agg, config and the policy's tensors and metadata."""
    for f in ("episodes.csv", "episodes.safetensors", "config.json"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f"{a.name}: {f} differs"
    assert (a / "theta_agg.json").exists() == (b / "theta_agg.json").exists()
    if (a / "theta_agg.json").exists():
        assert (a / "theta_agg.json").read_bytes() == (b / "theta_agg.json").read_bytes()
    ta, tb = load_file(a / "policy.safetensors"), load_file(b / "policy.safetensors")
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k].dtype == tb[k].dtype and ta[k].tobytes() == tb[k].tobytes(), k
    meta = [safe_open(str(p / "policy.safetensors"), "np").metadata() for p in (a, b)]
    assert meta[0] == meta[1]
    for p in (a, b):
        assert json.loads((p / "status.json").read_text())["status"] == "done"


def test_ray_gives_the_local_pools_runs_and_resumes(tiny_zoo, cluster, tmp_path):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    args = sweep_args(tiny_zoo, on_ray)
    run_cli(*sweep_args(tiny_zoo, local), "-j", "2", check=True)
    proc = run_cli(*args, "--backend", "ray", "--address", cluster, check=True)
    names = run_folders(local)
    assert len(names) == 2 and run_folders(on_ray) == names
    config = json.loads((on_ray / next(n for n in names if "multipolar" in n) / "config.json").read_text())
    assert sorted(s["kind"] for s in config["sources"]) == ["py", "zoo", "zoo"]
    for n in names:
        same_run(local / n, on_ray / n)
        assert f"done {n}: final return" in proc.stderr  # the per-run line of a log without a TTY
    assert "2 run(s) to train on 2 CPU(s)" in proc.stderr

    # a rerun keeps every finished run; one that is gone is trained again, and only that one
    stamp = {n: (on_ray / n / "status.json").stat().st_mtime_ns for n in names}
    again = run_cli(*args, "--backend", "ray", "--address", cluster, check=True)
    assert all(f"kept {n} (already complete)" in again.stderr for n in names)
    assert "to train" not in again.stderr
    lost = names[1]
    (on_ray / lost).rename(tmp_path / "lost")
    again = run_cli(*args, "--backend", "ray", "--address", cluster, check=True)
    assert "1 run(s) to train" in again.stderr and f"done {lost}" in again.stderr
    assert run_folders(on_ray) == names
    same_run(on_ray / lost, local / lost)
    assert all((on_ray / n / "status.json").stat().st_mtime_ns == stamp[n] for n in names if n != lost)


def plan(tiny_zoo: dict, runs: Path, seeds: list[int], timesteps: int = 256) -> list:
    family = get_family("cartpole")
    zoo = Zoo(tiny_zoo["zoo"])
    cfg = resolve(family, {"n_envs": 2, "n_steps": 64, "batch_size": 64}, timesteps)
    entries = resolve_all(["cartpole-i0-s1", "cartpole-i1-s1"], zoo, family)
    target = read(tiny_zoo["cartpole"]).get(4)
    return [make_transfer_job(family, target, "multipolar", s, cfg, entries, zoo, runs) for s in seeds]


def kill_when_training(name: str, killed: list[int], timeout: float = 300.0) -> None:
    """SIGKILL the worker process that trains `name`, once its run has started (the task's scratch
    folder's owner.json names the process, its status.json says "running")."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not killed:
        for d in SCRATCH.glob(f"{name}.partial-*") if SCRATCH.is_dir() else ():
            try:
                status = json.loads((d / "status.json").read_text())["status"]
                pid = json.loads((d / "owner.json").read_text())["pid"]
            except (OSError, ValueError, KeyError):
                continue
            if status == "running":
                time.sleep(0.5)
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
        time.sleep(0.05)


def test_failing_runs_are_reported_while_the_others_finish(tiny_zoo, cluster, tmp_path):
    runs = tmp_path / "runs"
    good, bad_config, bad_source, crashing = plan(tiny_zoo, runs, [1, 2, 3, 4], timesteps=2048)
    bad_config.config = {**bad_config.config, "gamma": 1.5}  # refused by the worker, when it resolves the config
    bad_source.source_records = [{**r, "content_hash": "sha256:" + "0" * 64} for r in bad_source.source_records]
    killed: list[int] = []
    killer = threading.Thread(target=kill_when_training, args=(crashing.name, killed), daemon=True)
    killer.start()
    log = io.StringIO()
    out = ray_backend.run_jobs([good, bad_config, bad_source, crashing], console=Console(file=log, width=200),
                               max_retries=0)  # no retry: the killed run fails, with its reason
    killer.join()
    assert killed
    by = {o.label: o for o in out}
    assert by[good.name].ok and not by[good.name].result["skipped"]
    assert not by[bad_config.name].ok and "invalid hyperparameters" in by[bad_config.name].error
    assert not by[bad_source.name].ok and "is not the one this run was trained with" in by[bad_source.name].error
    assert not by[crashing.name].ok and "its worker died 1 time(s), retries exhausted" in by[crashing.name].error
    for job in (bad_config, bad_source, crashing):
        assert f"failed {job.name}: " in log.getvalue()
    # the good run is in place; the one refused by its worker is kept partial, status failed, for inspection
    assert (runs / good.name / "policy.safetensors").is_file()
    assert not any((runs / j.name).exists() for j in (bad_config, bad_source, crashing))
    failed = list(runs.glob(f"{bad_config.name}.partial-*"))
    assert len(failed) == 1 and json.loads((failed[0] / "status.json").read_text())["status"] == "failed"
    # a rerun keeps the finished run and trains the failed ones again: the newest failure replaces the
    # one before, a success every one
    again = ray_backend.run_jobs([good, crashing, bad_config], console=Console(file=log, width=200))
    assert again[0].ok and again[0].result["skipped"]
    assert again[1].ok and not again[1].result["skipped"] and (runs / crashing.name / "policy.safetensors").is_file()
    assert not again[2].ok and [p.name for p in runs.glob(f"{bad_config.name}.partial-*")] != [failed[0].name]
    assert len(list(runs.glob(f"{bad_config.name}.partial-*"))) == 1
    assert not list(runs.glob(f"{crashing.name}.partial-*"))


def test_a_killed_worker_is_retried_and_every_run_lands_once(tiny_zoo, cluster, tmp_path):
    runs = tmp_path / "runs"
    args = sweep_args(tiny_zoo, runs, timesteps=2048)
    names = run_cli(*args, "--dry-run", check=True).stdout.split("\n")
    names = sorted(line.split("\t")[0] for line in names if line)
    victim = next(n for n in names if "multipolar" in n)
    killed: list[int] = []
    killer = threading.Thread(target=kill_when_training, args=(victim, killed), daemon=True)
    killer.start()
    proc = run_cli(*args, "--backend", "ray", "--address", cluster)
    killer.join()
    assert proc.returncode == 0, proc.stderr
    assert killed, "the run finished before its worker could be killed"
    assert f"restarted {victim}: its worker (pid {killed[0]}) died" in proc.stderr
    assert run_folders(runs) == names  # every run exactly once, nothing partial left
    for n in names:
        assert proc.stderr.count(f"done {n}:") == 1
        status = json.loads((runs / n / "status.json").read_text())
        assert status["status"] == "done" and status["timesteps"] == 2048
    assert not list(SCRATCH.glob(f"{victim}.partial-*"))  # the killed task's folder was removed by the retry


def test_without_ray_a_one_line_error(tiny_zoo, tmp_path):
    fake = tmp_path / "noray" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('no ray here')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(fake.parent), os.environ.get("PYTHONPATH", "")]),
           "PYTHONWARNINGS": "ignore"}
    proc = subprocess.run([sys.executable, "-m", "multipolar_cli", *sweep_args(tiny_zoo, tmp_path / "r"),
                           "--backend", "ray"], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip() == 'error: --backend ray needs Ray, which is not installed: pip install "multipolar[ray]"'
    assert not (tmp_path / "r").exists()
    for extra, fragment in ((["--backend", "spark"], "--backend 'spark': expected local or ray"),
                            (["--address", "auto"], "--address and --cpus-per-run are for --backend ray")):
        proc = run_cli(*sweep_args(tiny_zoo, tmp_path / "r"), *extra)
        assert proc.returncode == 2 and fragment in proc.stderr and "Traceback" not in proc.stderr


def test_an_address_where_nothing_answers_is_one_line_at_once(tiny_zoo, tmp_path):
    import socket

    with socket.socket() as s:  # a port just freed: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    proc = run_cli(*sweep_args(tiny_zoo, tmp_path / "r"), "--backend", "ray", "--address", f"127.0.0.1:{port}")
    assert proc.returncode == 2 and time.monotonic() - t0 < 60  # Ray's own retries took 13 minutes, deaf to Ctrl-C
    assert proc.stderr.strip() == f"error: --address 127.0.0.1:{port}: nothing answers there (Connection refused): " \
        "start the cluster's head with `ray start --head`, or give its address (HOST:6379 by default)", proc.stderr
    assert not (tmp_path / "r").exists()


def test_a_run_another_process_trains_is_left_to_it_until_it_stops(tiny_zoo, cluster, tmp_path):
    from tests.test_claims import hold

    runs, release = tmp_path / "runs", tmp_path / "release"
    held, free = plan(tiny_zoo, runs, [1, 2])
    holder = hold(runs, held.name, release, "release")  # a live process on this machine claims the first run
    log, result = io.StringIO(), {}
    driver = threading.Thread(target=lambda: result.update(
        out=ray_backend.run_jobs([held, free], console=Console(file=log, width=300))))
    driver.start()
    deadline = time.monotonic() + 300
    while not ((runs / free.name / "status.json").is_file() and f"waiting {held.name}" in log.getvalue()):
        assert time.monotonic() < deadline and driver.is_alive(), log.getvalue()
        time.sleep(0.1)
    time.sleep(1.5)
    assert driver.is_alive() and not (runs / held.name).exists()  # it waits for the holder
    assert f"pid {holder.pid} on " in log.getvalue()
    release.touch()  # the holder ends without the run: the driver takes it
    holder.wait(timeout=30)
    driver.join(timeout=300)
    assert not driver.is_alive()
    out = {o.label: o for o in result["out"]}
    assert all(o.ok and not o.result["skipped"] for o in out.values()), out
    assert (runs / held.name / "policy.safetensors").is_file()
    assert not list(runs.glob(".*claim*"))
