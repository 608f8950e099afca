"""Run training jobs one by one or in parallel worker processes, with a progress view of the running ones."""

from __future__ import annotations

import errno
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
import traceback
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from multipolar_cli.errors import UserError
from multipolar_cli.training.claims import RunBusy, wait_any


@dataclass
class Outcome:
    label: str
    ok: bool
    result: dict[str, Any] | None = None
    error: str | None = None


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def set_threads(n: int) -> None:
    """n threads for torch and for NumPy's BLAS (the source bank), here and in child processes.

    Small per-step matmuls gain nothing from a second thread, and two runs side by side (-j 2 on
    2 cores) lose a lot when each also spawns BLAS threads (benchmarks/throughput.py).
    """
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    threadpool_limits(n)
    for var in THREAD_VARS:
        os.environ[var] = str(n)


_QUEUE: Any = None
_RUNNING = False  # a worker is inside a job (SIGINT must let it remove its unfinished run folder)


def _worker_init(q: Any, threads: int, parent: int) -> None:
    global _QUEUE
    # first: a Ctrl-C while torch is still importing (set_threads, ~2 s) ends the worker quietly, not in
    # the pool's "Exception in initializer" traceback
    signal.signal(signal.SIGINT, _worker_sigint)
    _QUEUE = q
    _die_with_parent(parent)
    set_threads(threads)


def _worker_sigint(signum: int, frame: Any) -> None:
    if _RUNNING:
        raise KeyboardInterrupt
    os._exit(130)  # idle: nothing to clean up, and no traceback from the pool's queue wait


def _die_with_parent(parent: int, poll: float = 0.5) -> None:
    """End this worker when the process that started it (pid `parent`, passed in: a spawned worker
    may start after its parent was already killed) is gone, kill -9 of the CLI included: its
    unfinished run folder is left to `clean` (its owner.json names this dead process)."""
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll)
            if os.getppid() != parent:  # re-parented: the parent died
                os._exit(1)

    threading.Thread(target=watch, name="multipolar-parent-watch", daemon=True).start()


def _worker_run(index: int, job: Any) -> dict[str, Any]:
    global _RUNNING
    from multipolar_cli.training.jobs import execute

    def report(steps: int, mean_return: float | None) -> None:
        _QUEUE.put((index, os.getpid(), steps, mean_return))

    _RUNNING = True
    report(0, None)  # started: which runs a pool that breaks was running
    try:
        return execute(job, report)
    except KeyboardInterrupt:  # its run folder is removed; exit rather than take the pool's next job
        os._exit(130)
    finally:
        _RUNNING = False


def _announce(console: Console, o: Outcome) -> None:
    """One line per finished job: the record that survives in logs where bars do not render."""
    label = escape(o.label)  # labels and errors are text: "[...]" in them is not markup
    if not o.ok:
        console.print(f"[red]failed[/red] {label}: {escape(o.error or '')}", highlight=False)
    elif o.result.get("skipped"):
        console.print(f"[dim]kept[/dim] {label} (already complete)", highlight=False)
    else:
        r = o.result.get("final_return")
        console.print(f"[green]done[/green] {label}: final return {'n/a' if r is None else f'{r:.1f}'}",
                      highlight=False)


class RunsView:
    """What a batch of runs shows, for both backends: on a terminal one overall row (runs done /
    running / failed, env steps per second summed over the workers, ETA) and a bar per running run
    only, so that a sweep of hundreds of runs costs the driver a few rows of rendering; otherwise one
    line per finished or restarted run. Thread-safe (the local pool reports from a drain thread)."""

    def __init__(self, console: Console, jobs: Sequence[Any], todo: list[int]):
        self.console, self.jobs = console, jobs
        self.live = console.is_terminal
        self.total = {i: jobs[i].total_steps for i in todo}
        self.steps: dict[int, int] = {}
        self.pids: dict[int, int] = {}
        self.ended: set[int] = set()
        self.waited: set[int] = set()  # runs another process was training when we came to them
        self.parked: set[int] = set()  # ... and that are not yet tried again
        self.done = self.failed = 0
        self.n = len(todo)
        self.bars: dict[int, TaskID] = {}
        self.progress: Progress | None = None
        self._lock = threading.RLock()
        if self.live:
            # the numbers first, in the description: on a narrow terminal rich cuts the columns on the right
            self.progress = Progress(TextColumn("{task.description}"), BarColumn(bar_width=20),
                                     TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console,
                                     transient=False)
            self.sweep = self.progress.add_task(self._summary(None), total=max(1, sum(self.total.values())),
                                                info="")
            self.progress.start()

    def _summary(self, speed: float | None) -> str:
        text = f"runs {self.done}/{self.n} done, {len(self.pids)} running, {self.failed} failed"
        if waiting := len(self.waited - self.ended):
            text += f", {waiting} trained elsewhere"
        if not speed:
            return text
        left = max(0, sum(self.total.values()) - sum(self.steps.values())) / speed
        return f"{text} | {speed:,.0f} steps/s | ETA {int(left // 3600)}:{int(left % 3600 // 60):02d}:{int(left % 60):02d}"

    def report(self, index: int, pid: int, steps: int, mean_return: float | None) -> None:
        with self._lock:
            if index not in self.total or index in self.ended or index in self.parked:  # (raced the result)
                return
            old = self.pids.get(index)
            if old is not None and old != pid:
                self.console.print(f"[yellow]restarted[/yellow] {self.jobs[index].label}: its worker (pid {old}) died",
                                   highlight=False)
            self.pids[index] = pid
            self.steps[index] = min(steps, self.total[index])
            if self.progress is not None:
                if index not in self.bars:
                    self.bars[index] = self.progress.add_task(self.jobs[index].label, total=self.total[index], info="")
                ret = "-" if mean_return is None else f"{mean_return:,.1f}"
                self.progress.update(self.bars[index], completed=self.steps[index],
                                     info=f"{self.steps[index]:,}/{self.total[index]:,} steps, return {ret}")

    def waiting(self, index: int, holder: str) -> None:
        """Run `index` is being trained by another process: not running here (said once) until `resume`.
        (A pool worker's "started" report may come after this: it is dropped.)"""
        with self._lock:
            self.parked.add(index)
            self.pids.pop(index, None)
            self.steps.pop(index, None)
            if self.progress is not None and index in self.bars:
                self.progress.remove_task(self.bars.pop(index))
            if index not in self.waited:
                self.waited.add(index)
                self.console.print(f"[yellow]waiting[/yellow] {escape(self.jobs[index].label)}: {escape(holder)} is "
                                   "training it (in the same runs folder); it is taken here only if that stops",
                                   highlight=False)

    def resume(self, indices: Sequence[int]) -> None:
        with self._lock:
            self.parked.difference_update(indices)

    def running(self) -> dict[int, int]:
        """{job index: its worker's pid} of the runs that have reported and not finished."""
        with self._lock:
            return dict(self.pids)

    def finished(self, index: int, outcome: Outcome) -> None:
        with self._lock:
            self.ended.add(index)
            if outcome.ok:
                self.done += 1
                self.steps[index] = self.total[index]
            else:
                self.failed += 1
                self.steps.pop(index, None)
                self.total.pop(index)
            self.pids.pop(index, None)
            if self.progress is not None and index in self.bars:
                self.progress.remove_task(self.bars.pop(index))
            _announce(self.console, outcome)

    def refresh(self) -> None:
        with self._lock:
            if self.progress is None:
                return
            # rich's estimate over its recent samples of the summed steps: env steps/s over the cluster
            self.progress.update(self.sweep, completed=sum(self.steps.values()), total=max(1, sum(self.total.values())))
            self.progress.update(self.sweep, description=self._summary(self.progress.tasks[0].speed))

    def close(self) -> None:
        with self._lock:
            if self.progress is not None:
                self.refresh()
                self.progress.stop()


def _interrupt(pool: ProcessPoolExecutor, grace: float = 30.0) -> None:
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for p in procs:
        if p.is_alive():
            try:
                os.kill(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(5.0)  # reaped, so that its unfinished folder is seen as an ended process's
    pool.shutdown(wait=False, cancel_futures=True)


# a runs folder that cannot take any more files fails every run after this one: the sweep stops at once
# (one line, exit 2) rather than train each remaining run to fail at its first write
STOPS_EVERY_RUN = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.ENAMETOOLONG})


def _failure(label: str, e: Exception, outcomes: list[Outcome | None]) -> Outcome:
    """A job's exception as its outcome; one that fails every run after it (STOPS_EVERY_RUN) is raised
    instead, as one line saying how many runs are not finished."""
    if isinstance(e, OSError) and e.errno in STOPS_EVERY_RUN:
        where = f": {e.filename}" if e.filename else ""
        raise UserError(f"{e.strerror or e}{where} ({sum(o is None for o in outcomes)} run(s) not finished: rerun "
                        "the same command to resume once this is mended)") from None
    return Outcome(label, False, error=str(e) if isinstance(e, UserError) else f"{type(e).__name__}: {e}")


POOL_RESTARTS = 2  # times a run may be in flight when its pool breaks and still be retried (as Ray's)


def _pool_round(ctx: Any, q: Any, threads: int, workers: int, jobs: Sequence[Any], pending: list[int],
                outcomes: list[Outcome | None], view: RunsView, busy: set[int]) -> set[int] | None:
    """Run the `pending` jobs in one process pool, filling in their outcomes. None if all ran; if the pool
    broke (a worker died), which leaves the outcomes of the runs it was doing or had not started None,
    the pids of the workers that died on their own (the pool then terminates the others: SIGTERM).
    `busy` is set to the runs another process was training (their outcomes stay None)."""
    view.resume(sorted(busy))  # the last round's: tried again now
    busy.clear()
    pool = ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                               initializer=_worker_init, initargs=(q, threads, os.getpid()))
    broken = False
    try:
        futures = {pool.submit(_worker_run, i, jobs[i]): i for i in pending}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                outcomes[i] = Outcome(jobs[i].label, True, fut.result())
            except BrokenProcessPool:
                broken = True
                continue
            except RunBusy as e:
                busy.add(i)
                _parked(jobs[i], e.seen)
                view.waiting(i, e.holder)
                continue
            except Exception as e:  # noqa: BLE001 - (a stop of every run is raised: the others are stopped below)
                outcomes[i] = _failure(jobs[i].label, e, outcomes)
            view.finished(i, outcomes[i])
        pool.shutdown()
    except BaseException:
        # Ctrl-C reached the whole process group, or SIGTERM / SIGINT only this process: the
        # workers get SIGINT, which removes their unfinished run folders, and are waited for;
        # what a worker could not remove (stopped between two steps) goes after them
        _interrupt(pool)
        _remove_debris(jobs)
        raise
    if not broken:
        return None
    procs = (getattr(pool, "_processes", None) or {}).items()  # (the pool keeps its dead workers here)
    return {pid for pid, p in procs if p.exitcode is not None and p.exitcode != -signal.SIGTERM}


def _parked(job: Any, seen: str) -> None:
    """Job `job` found its run busy, its folder then `seen` (`claims.fingerprint`): kept with --overwrite
    if the holder replaces it (`jobs.run_to_keep`)."""
    if job.overwrite and job.busy_seen is None:  # (the first time: what the folder held before any holder)
        job.busy_seen = seen


def _remove_debris(jobs: Sequence[Any]) -> None:
    from pathlib import Path

    from multipolar_cli.fileio import leftovers, remove

    for runs in {str(j.runs) for j in jobs if hasattr(j, "runs")}:
        remove(leftovers(Path(runs), failed_too=False))


def run_jobs(jobs: Sequence[Any], workers: int = 1, threads: int = 1, console: Console | None = None) -> list[Outcome]:
    """Run every job; a failing job is reported and does not stop the others."""
    console = console or Console(stderr=True)
    if workers < 1:
        raise UserError(f"-j must be at least 1, got {workers}")
    outcomes: list[Outcome | None] = [None] * len(jobs)
    view = RunsView(console, jobs, list(range(len(jobs))))
    try:
        if workers == 1 or len(jobs) == 1:
            from multipolar_cli.training.jobs import execute

            set_threads(threads)
            pid = os.getpid()

            def update(i: int, steps: int, mean_return: float | None) -> None:
                view.report(i, pid, steps, mean_return)
                view.refresh()

            pending = list(range(len(jobs)))
            while pending:
                busy = []
                for i in pending:
                    job = jobs[i]
                    try:
                        outcomes[i] = Outcome(job.label, True, execute(job, lambda s, r, i=i: update(i, s, r)))
                    except RunBusy as e:  # another process trains it: the others first, then wait for it
                        busy.append(i)
                        _parked(job, e.seen)
                        view.waiting(i, e.holder)
                        continue
                    except Exception as e:  # noqa: BLE001 - one failing run must not stop a sweep
                        outcomes[i] = _failure(job.label, e, outcomes)
                        if not isinstance(e, UserError):
                            console.print(traceback.format_exc(), style="dim")
                    view.finished(i, outcomes[i])
                if busy:
                    wait_any((jobs[i].runs, jobs[i].name) for i in busy)
                    view.resume(busy)
                pending = busy
        else:
            for var in THREAD_VARS:  # children read these when their BLAS loads, before our initializer
                os.environ[var] = str(threads)
            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            stop = threading.Event()

            def drain() -> None:
                while not stop.is_set():
                    try:
                        view.report(*q.get(timeout=0.2))
                    except queue.Empty:
                        pass
                    view.refresh()

            drainer = threading.Thread(target=drain, daemon=True)
            drainer.start()
            try:
                # a worker that dies (killed, out of memory) breaks the whole pool: the unfinished runs go to
                # a new pool; a run that was in flight at POOL_RESTARTS + 1 breaks fails (as Ray's retries)
                deaths = [0] * len(jobs)
                busy: set[int] = set()
                while pending := [i for i, o in enumerate(outcomes) if o is None]:
                    before = view.running()
                    dead = _pool_round(ctx, q, threads, workers, jobs, pending, outcomes, view, busy)
                    if dead is None:
                        if not busy:
                            break
                        # only runs that other processes train are left: a new pool once one is free
                        wait_any((jobs[i].runs, jobs[i].name) for i in busy)
                        time.sleep(0.5)  # (the drain thread's last reports of the old pool: dropped)
                        continue
                    time.sleep(0.5)  # the drain thread's last reports of the dead pool (it polls every 0.2 s)
                    # the runs of the workers that died; else those that started in that pool; else the first
                    now = {i: pid for i, pid in view.running().items() if outcomes[i] is None}
                    hit = [i for i, pid in now.items() if pid in dead] or \
                        [i for i, pid in now.items() if before.get(i) != pid] or pending[:workers]
                    for i in hit:
                        deaths[i] += 1
                        if deaths[i] > POOL_RESTARTS:
                            outcomes[i] = Outcome(jobs[i].label, False, error=f"its worker process died {deaths[i]} "
                                                  "time(s) (killed, or out of memory): retries exhausted")
                            view.finished(i, outcomes[i])
                    _remove_debris(jobs)  # the dead pool's unfinished folders
                    if left := sum(o is None for o in outcomes):
                        console.print(f"[yellow]restarting[/yellow] {left} unfinished run(s) in a new pool: a worker "
                                      "process died (killed, or out of memory)", highlight=False)
            finally:
                stop.set()
                drainer.join()
                while True:  # last reports that raced the end
                    try:
                        view.report(*q.get_nowait())
                    except queue.Empty:
                        break
    finally:
        view.close()
    return [o for o in outcomes if o is not None]
