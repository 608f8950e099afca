"""Run target runs as Ray tasks: one run per task, on any machine of a Ray cluster.

The same contract as the local pool (`runner.run_jobs`): a plan of `TransferJob`s in, one `Outcome`
per job out, the same run folders. Nothing needs a shared filesystem:

- the driver (the `multipolar` command) resolves every source first and puts each one into Ray's object
  store once (`ray.put`); a task gets the job and references to its sources. Python controllers are
  code, not data: a task re-imports them from their pinned reference, so their package must be
  installed on the workers (as multipolar itself must be);
- a task trains into a folder of its own on its worker (`jobs.train_into`) and returns the run's files
  as bytes; the driver writes them into a `.partial-*` folder and renames it into place (`install_run`),
  so a run folder appears complete or not at all, and only on the driver's machine;
- the driver claims a run while its task is in flight (`claims`), so two commands training into one runs
  folder split its runs; it submits only as many tasks as the cluster can run at once (or `-j`);
- runs already complete are skipped, so a rerun resumes; a task whose worker dies is retried
  (`max_retries`, bounded), ordinary errors are not (they are deterministic): the run is reported
  failed with its reason, and the other runs go on.

Each task uses `threads` torch and BLAS threads (one by default), as the local workers do, so the same
plan and seeds give bit-identical episodes and policies on either backend.
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console

from multipolar_cli import __version__
from multipolar_cli.errors import UserError
from multipolar_cli.training import claims
from multipolar_cli.training.runner import Outcome, RunsView, _announce, _parked

MAX_RETRIES = 2  # re-runs of a task whose worker process died (a crash is not retried forever)
INSTALL_HINT = 'pip install "multipolar[ray]"'
RUN_FILES = ("config.json", "episodes.csv", "episodes.safetensors", "theta_agg.json", "policy.safetensors",
             "status.json")  # what a run folder holds; status.json last (see jobs.train_into)
MAX_RUN_BYTES = 1 << 30  # a run's files, returned through the object store: a few hundred KB in practice


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UserError(f"--backend ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


# ----------------------------------------------------------------------------------------------
# on the workers


class Tracker:
    """A Ray actor on the driver's side of the progress: the latest (steps, mean return) per run.

    Tasks report at most twice a second (`callbacks.Progress`); the driver drains it as often. Only the
    latest report per run is kept, so a slow driver never makes it grow.
    """

    def __init__(self) -> None:
        self.latest: dict[int, tuple[int, int, float | None]] = {}

    def report(self, index: int, pid: int, steps: int, mean_return: float | None) -> None:
        self.latest[index] = (pid, steps, mean_return)

    def drain(self) -> dict[int, tuple[int, int, float | None]]:
        out, self.latest = self.latest, {}
        return out


def _scratch() -> Path:
    return Path(tempfile.gettempdir()) / "multipolar-ray"


def train_run(index: int, job: Any, payload: list, tracker: Any, threads: int, version: str) -> dict[str, Any]:
    """One run on a worker: {"ok", "files": {name: bytes}, "status" or "error"}. Never raises for an
    error of the run itself (Ray would retry it; it would fail the same way again)."""
    import ray

    from multipolar_cli.envs import get_family
    from multipolar_cli.fileio import leftovers, remove
    from multipolar_cli.training.jobs import new_partial, train_into
    from multipolar_cli.training.runner import set_threads
    from multipolar_cli.zoo.refs import rebuild
    from multipolar_cli.zoo.store import Zoo

    pid = os.getpid()
    tracker.report.remote(index, pid, 0, None)  # started (or restarted, after a worker died)
    if version != __version__:
        return {"ok": False, "files": {}, "error": f"the worker runs multipolar {__version__}, the driver {version}: "
                                                   f"install the same version on every machine"}
    set_threads(threads)
    scratch = _scratch()
    remove(leftovers(scratch, failed_too=False))  # folders of tasks whose worker was killed on this machine
    work = new_partial(scratch, job.name)
    try:
        sources = ray.get([p for p in payload if p is not None])
        job.payload = None
        if job.method != "mlp":  # MLP sources from the driver; controllers imported here, their hash checked
            family = get_family(job.family)
            it = iter(sources)
            job.payload = [next(it) if p is not None else rebuild([rec], Zoo(job.zoo), family, trust_code=True)[0].actor
                           for p, rec in zip(payload, job.source_records, strict=True)]

        def report(steps: int, mean_return: float | None) -> None:
            tracker.report.remote(index, pid, steps, mean_return)

        try:
            status = train_into(job, work, report)
            out: dict[str, Any] = {"ok": True, "status": status}
        except UserError as e:
            out = {"ok": False, "error": str(e)}
        except Exception as e:  # noqa: BLE001 - reported as the run's reason, the sweep goes on
            out = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        # what train_into wrote, a failed run's status too (kept for inspection as the local backend does)
        out["files"] = {f.name: f.read_bytes() for f in work.iterdir() if f.is_file() and f.name in RUN_FILES}
        return out
    except UserError as e:  # a controller that no longer imports, or whose code changed
        return {"ok": False, "files": {}, "error": str(e)}
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# on the driver


def connect(ray: Any, address: str | None, num_cpus: int | None) -> bool:
    """Connect to the cluster at `address` ("auto": the one started on this machine with `ray start`),
    or start a local Ray instance; True when this call made the connection (and so ends it)."""
    import logging

    if ray.is_initialized():  # a caller's own session (library use, tests)
        return False
    if address is not None:
        _check_reachable(address)
    # Ray's own SIGTERM handler dumps a stack trace and aborts: SIGTERM keeps meaning Ctrl-C here
    on_sigterm = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
    try:
        ray.init(address=address or "local", num_cpus=num_cpus if address is None else None, include_dashboard=False,
                 log_to_driver=False, logging_level=logging.WARNING)
    except ConnectionError as e:
        raise UserError(f"--address {address}: cannot connect to a Ray cluster ({str(e).splitlines()[0]})") from None
    finally:
        if on_sigterm is not None:
            signal.signal(signal.SIGTERM, on_sigterm)
    return True


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """A cluster's HOST:PORT answers, or one line: Ray itself retries an address where nothing listens
    for many minutes, deaf to Ctrl-C. ("auto" and ray:// client addresses are Ray's to find.)"""
    import socket

    host, _, port = address.rpartition(":")
    if address == "auto" or "://" in address or not host or not (port.isascii() and port.isdigit()):
        return
    if not 0 < int(port) < 65536:
        raise UserError(f"--address {address}: {port} is not a port (1 to 65535)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except (OSError, ValueError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e) or type(e).__name__
        raise UserError(f"--address {address}: nothing answers there ({why}): start the cluster's head with "
                        f"`ray start --head`, or give its address (HOST:6379 by default)") from None


def _resolve_payloads(ray: Any, jobs: Sequence[Any], todo: list[int]) -> tuple[dict[int, list], dict[int, str]]:
    """Per job: one object reference per source (None for a controller, which the worker imports),
    each source put into the object store once however many runs use it; or why it cannot run."""
    from multipolar_cli.envs import get_family
    from multipolar_cli.zoo.refs import rebuild
    from multipolar_cli.zoo.sources import SourceActor
    from multipolar_cli.zoo.store import Zoo

    stored: dict[tuple, Any] = {}
    payloads: dict[int, list] = {}
    errors: dict[int, str] = {}
    for i in todo:
        job = jobs[i]
        refs: list = []
        try:
            for rec in job.source_records:
                key = (job.zoo, rec.get("kind", "zoo"), rec.get("pinned", rec["id"]), rec["content_hash"])
                if key not in stored:  # resolved again, its content hash checked, as a local worker would
                    actor = rebuild([rec], Zoo(job.zoo), get_family(job.family), trust_code=True)[0].actor
                    stored[key] = ray.put(actor) if isinstance(actor, SourceActor) else None
                refs.append(stored[key])
        except UserError as e:
            errors[i] = str(e)
            continue
        payloads[i] = refs
    return payloads, errors


def _install(job: Any, result: dict[str, Any]) -> Outcome:
    """Write a task's files into a `.partial-*` folder on this machine (status.json last) and, if the run
    is done, rename it into place; a failed run's folder stays partial, for inspection (`clean`)."""
    from multipolar_cli.fileio import atomic_write, failed_attempts, remove
    from multipolar_cli.training.jobs import install_run, new_partial

    files = result.get("files", {})
    runs = Path(job.runs)
    work = None
    if files:
        work = new_partial(runs, job.name)
        for name in sorted(files, key=lambda n: n == "status.json"):
            if name not in RUN_FILES:  # only the files a run writes, under their own names
                continue
            atomic_write(work / name, lambda p, data=files[name]: p.write_bytes(data))
    if not result["ok"]:
        if work is not None:  # the newest failure is the one to read
            remove(failed_attempts(runs, job.name, keep=work))
        return Outcome(job.label, False, error=result["error"])
    kept = not install_run(work, runs / job.name, job.overwrite)
    return Outcome(job.label, True, {"name": job.name, "path": str(runs / job.name),
                                     "final_return": result["status"]["final_return"], "skipped": kept})


def _lost(ray: Any, e: Exception, retries: int) -> str:
    """Why a task gave no result: it raised outside the run (not retried), or its worker kept dying."""
    if isinstance(e, ray.exceptions.RayTaskError):
        cause = getattr(e, "cause", None) or e
        first = (str(cause).strip().splitlines() or [""])[0]
        return f"{type(cause).__name__}: {first[:200]}"
    first = (str(e).strip().splitlines() or [""])[0]
    return f"its worker died {retries + 1} time(s), retries exhausted ({type(e).__name__}: {first[:200]})"


def run_jobs(jobs: Sequence[Any], workers: int | None = None, threads: int = 1, console: Console | None = None,
             address: str | None = None, cpus_per_run: float | None = None,
             max_retries: int = MAX_RETRIES) -> list[Outcome]:
    """Run every job as a Ray task; a failing job is reported and does not stop the others.

    workers: at most this many runs at once (None: as many as the cluster's free CPUs allow); a local
    Ray instance started here gets workers x cpus_per_run CPUs (None: all of this machine's).
    cpus_per_run: CPUs Ray reserves per task (default: `threads`).
    """
    from multipolar_cli.training.jobs import TransferJob, kept_result, run_to_keep

    ray = import_ray()
    console = console or Console(stderr=True)
    if any(not isinstance(j, TransferJob) for j in jobs):
        raise UserError("--backend ray runs target runs (transfer, sweep) only")
    if workers is not None and workers < 1:
        raise UserError(f"-j must be at least 1, got {workers}")
    cpus = float(threads if cpus_per_run is None else cpus_per_run)
    if not 0 < cpus <= 1024:
        raise UserError(f"--cpus-per-run must be above 0 (and at most 1024), got {cpus_per_run}")
    if not 0 <= max_retries <= 100:
        raise UserError(f"max_retries must be within 0..100, got {max_retries}")
    outcomes: list[Outcome | None] = [None] * len(jobs)
    todo = []
    for i, job in enumerate(jobs):  # complete runs are kept: a rerun resumes where the last one stopped
        done = run_to_keep(job)
        if done is not None:
            outcomes[i] = Outcome(job.label, True, kept_result(job, done))
            _announce(console, outcomes[i])
        else:
            todo.append(i)
    if not todo:
        return [o for o in outcomes if o is not None]

    owned = connect(ray, address, None if workers is None else max(1, int(-(-workers * cpus // 1))))
    try:
        cluster = int(ray.cluster_resources().get("CPU", 0))
        if cluster < cpus:
            raise UserError(f"--cpus-per-run {cpus:g}: the Ray cluster has only {cluster} CPU(s)")
        at_once = min(len(todo), int(cluster // cpus), workers or len(todo))
        console.print(f"ray: {len(todo)} run(s) to train on {cluster} CPU(s), {cpus:g} per run, "
                      f"up to {at_once} at once", highlight=False)
        payloads, errors = _resolve_payloads(ray, jobs, todo)
        view = RunsView(console, jobs, todo)
        for i, reason in errors.items():
            outcomes[i] = Outcome(jobs[i].label, False, error=reason)
            view.finished(i, outcomes[i])
        tracker = ray.remote(num_cpus=0)(Tracker).remote()
        task = ray.remote(train_run).options(num_cpus=cpus, max_retries=max_retries, retry_exceptions=False,
                                             name="multipolar-run")
        queue = [i for i in todo if i in payloads]
        pending: dict[Any, int] = {}
        # the driver claims each run while its task is in flight (`claims`: another command training into
        # the same runs folder leaves it alone), so it submits no more tasks than the cluster's CPUs can run
        held: dict[int, claims.Claim] = {}
        waiting: list[int] = []
        looked = sized = 0.0
        try:
            while queue or pending or waiting:
                if waiting and time.monotonic() - looked > claims.POLL_SECONDS:
                    looked = time.monotonic()
                    free = [i for i in waiting if claims.holder(jobs[i].runs, jobs[i].name) is None]
                    queue += free
                    view.resume(free)
                    waiting = [i for i in waiting if i not in free]
                if time.monotonic() - sized > 10.0:  # (nodes join and leave)
                    sized = time.monotonic()
                    at_once = max(1, int(ray.cluster_resources().get("CPU", 0) // cpus))
                # -j N: N in flight, more than the cluster holds now if asked (what an autoscaler sees)
                while queue and len(pending) < (workers or at_once):
                    i = queue.pop(0)
                    job = jobs[i]
                    seen = claims.fingerprint(Path(job.runs) / job.name)
                    done = run_to_keep(job)
                    try:
                        claim = None if done is not None else claims.take(job.runs, job.name)
                    except UserError as e:  # (this run's claim file: its failure alone, as on the local backend)
                        outcomes[i] = Outcome(job.label, False, error=str(e))
                        view.finished(i, outcomes[i])
                        continue
                    if done is None and claim is None:
                        waiting.append(i)
                        _parked(job, seen)
                        view.waiting(i, claims.holder(job.runs, job.name) or "another process")
                        continue
                    if claim is not None:
                        done = run_to_keep(job)
                    if done is not None:  # finished by the process we waited for
                        if claim is not None:
                            claim.release()
                        outcomes[i] = Outcome(job.label, True, kept_result(job, done))
                        view.finished(i, outcomes[i])
                        continue
                    held[i] = claim
                    pending[task.remote(i, jobs[i], payloads[i], tracker, threads, __version__)] = i
                if pending:
                    ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.25)
                else:
                    ready = []
                    time.sleep(0.25)
                for index, (pid, steps, ret) in ray.get(tracker.drain.remote()).items():
                    view.report(index, pid, steps, ret)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        outcomes[i] = _install(jobs[i], ray.get(ref))
                    except ray.exceptions.RayError as e:  # e.g. the worker died more often than we retry
                        outcomes[i] = Outcome(jobs[i].label, False, error=_lost(ray, e, max_retries))
                    finally:
                        held.pop(i).release()
                    view.finished(i, outcomes[i])
                view.refresh()
        except BaseException:  # Ctrl-C / SIGTERM: stop the tasks; no run folder was started on this side
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            for c in held.values():
                c.release()
            view.close()
            ray.kill(tracker)
    finally:
        if owned:
            ray.shutdown()
    return [o for o in outcomes if o is not None]
