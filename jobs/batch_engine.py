"""The engine half of ``batch``: what a task is, how one runs in a worker process, and the local
engine, a process pool, that runs many of them (jobs/batch_ray.py is the other engine, on Ray).

Why a seam of plain frozen dataclasses: the same ``Task`` goes to a process pool on this machine or
to Ray workers on many, so a task names everything it needs by value (paths, JSON-able options) and
its result comes back the same way; the engines know nothing of the jobs, and ``jobs.batch`` knows
nothing of how tasks are spread.

``run_task`` runs one task in the process it is called in (a worker): the job's runner from
``jobs.batch.TASK_RUNNERS``, with torch and the BLAS libraries held to one thread (many workers on
few cores), timed, and its peak memory measured (``peak_rss_mb``: on Linux the peak is reset before
the task through /proc/self/clear_refs, so it is this task's, not the worker's earlier ones';
elsewhere getrusage's peak of the whole worker). It never raises: a failure is a TaskResult
"failed" whose error is the exception's class and first line.

``LocalEngine`` runs the tasks in a ``concurrent.futures.ProcessPoolExecutor`` with the "spawn"
start method (fork copies a parent's threads and torch's state, which is unsafe), at most
``workers`` at once. A task whose TaskResult is "failed" runs again up to ``retries`` more times. A
worker process that dies (killed, a segfault, the out-of-memory killer) breaks the whole pool, and
the pool then stops every other worker too; so each worker marks the task it runs with a file in a
private folder, and turns that mark into "terminated" when the pool stops it (SIGTERM, which also
unwinds the task, so that its atomic writes remove their temporary files). After a
break the task still marked "running" is the one whose process died: it counts an attempt; the
others, stopped or not yet started, are run again on a fresh pool without counting one. Where no
mark says which task it was, every task that had started counts an attempt (and where none had,
every task that was in the pool), so a pool that keeps breaking always ends.
"""
from __future__ import annotations

import importlib
import multiprocessing
import os
import resource
import signal
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

from core.errors import UsageError

JOBS = ("convert", "fuse", "dataset-build", "synth-eval")
STATUSES = ("done", "failed", "skipped")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")  # read when torch/numpy load
RUNNERS_MODULE = "jobs.batch"  # its TASK_RUNNERS: job name -> function(Task) that does one task
WORKER_DIED = ("WorkerDied: the worker process ended while running the task (killed, crashed or out of "
               "memory)")


@dataclass(frozen=True)
class Task:
    """One unit of a batch. task_id: unique within a batch, the input's name (file or folder name);
    job: one of JOBS; inputs: absolute paths the task reads (files, or folders: every file in them),
    hashed for the manifest; output: the final output path (a file or a folder), written atomically;
    options: the job's JSON-able options (part of the manifest key)."""

    task_id: str
    job: str
    inputs: tuple[str, ...]
    output: str
    options: Mapping[str, Any]


@dataclass(frozen=True)
class TaskResult:
    """How one task ended. status: "done", "failed" or "skipped" (up to date, not run); seconds: its
    run time; peak_rss_mb: the worker process's peak resident memory while it ran the task (None when
    not measured); output: the output path when done or skipped; error: one sentence, the
    exception's class and message, when failed; attempts: how many times it was run."""

    task_id: str
    status: str
    seconds: float
    peak_rss_mb: float | None
    output: str | None
    error: str | None
    attempts: int


class Engine(Protocol):
    """Runs every task with ``worker`` in other processes, at most ``workers`` at once; a task whose
    worker process died or whose TaskResult is "failed" runs again up to ``retries`` more times;
    ``on_result`` is called in the calling process as each task ends (after its last attempt);
    results come back in the order of ``tasks``; one task's failure never stops the others."""

    name: str

    def run(self, tasks: Sequence[Task], *, worker: Callable[[Task], TaskResult] = ..., retries: int = 1,
            on_result: Callable[[TaskResult], None] | None = None) -> list[TaskResult]: ...


# ---- one task, in a worker ---------------------------------------------------------------------------
def error_sentence(error: BaseException) -> str:
    """An exception as one line: its class and the first line of its message."""
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0]}" if lines else type(error).__name__


def single_threaded() -> None:
    """Hold torch and the BLAS libraries to one thread in this process: a pool of N workers on N cores
    gains nothing from threads inside each and loses to oversubscription. The environment variables
    act on libraries loaded later; torch, when already loaded, is told directly."""
    for name in THREAD_VARIABLES:
        os.environ[name] = "1"
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _reset_peak_rss() -> None:
    try:  # Linux: "5" resets the peak resident set size (VmHWM) of this process
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def peak_rss_mb() -> float | None:
    """This process's peak resident memory in MB: VmHWM (since the last reset) where /proc has it,
    else getrusage's peak over the process's life."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return round(peak / (1024 * 1024 if sys.platform == "darwin" else 1024), 1) if peak else None


def task_runner(job: str) -> Callable[[Task], None]:
    """The function that does one task of ``job`` (jobs.batch.TASK_RUNNERS, imported here, late:
    that module imports this one)."""
    runners = importlib.import_module(RUNNERS_MODULE).TASK_RUNNERS
    if job not in runners:
        raise UsageError(f"batch jobs are {', '.join(runners)}, not {job!r}")
    return runners[job]


def run_task(task: Task) -> TaskResult:
    """Run one task here (a worker process); never raises: a failure is TaskResult "failed"."""
    single_threaded()
    _reset_peak_rss()
    started = time.perf_counter()
    try:
        task_runner(task.job)(task)
        single_threaded()  # torch loaded by the task: one thread for the next one too
        status, error = "done", None
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - every failure is reported, none escapes
        status, error = "failed", error_sentence(exc)
    return TaskResult(task.task_id, status, round(time.perf_counter() - started, 3), peak_rss_mb(),
                      task.output if status == "done" else None, error, 1)


# ---- the worker side of the local engine -------------------------------------------------------------
_marks: Path | None = None  # the engine's folder of "this task is running" marks
_running_mark: Path | None = None  # the mark of the task this worker runs now


def _init_worker(marks: str) -> None:
    """Pool initializer: one thread, the marks folder, and a SIGTERM handler that says "stopped by the
    pool" for the task it interrupts (the pool stops every worker when one dies)."""
    global _marks
    single_threaded()
    _marks = Path(marks)
    signal.signal(signal.SIGTERM, _on_sigterm)


class _StoppedByPool(BaseException):
    """Raised in a worker by SIGTERM during a task: unwinds it, so that its atomic writes remove
    their temporary files, before the process exits."""


def _on_sigterm(signum, frame) -> None:
    mark = _running_mark
    if mark is None:  # idle: nothing to unwind
        os._exit(128 + signum)
    try:
        os.replace(mark, mark.with_suffix(".terminated"))
    except OSError:
        pass
    raise _StoppedByPool


def _run_marked(worker: Callable[[Task], TaskResult], task: Task, key: str) -> TaskResult:
    """``worker(task)`` with the mark ``key``.running present while it runs."""
    global _running_mark
    mark = _marks / f"{key}.running"
    mark.touch()
    _running_mark = mark
    try:
        return worker(task)
    except _StoppedByPool:
        os._exit(128 + signal.SIGTERM)
    finally:
        _running_mark = None
        mark.unlink(missing_ok=True)


# ---- the local engine ----------------------------------------------------------------------------------
def check_tasks(tasks: Sequence[Task], retries: int) -> list[Task]:
    """The tasks as a list, after the checks every engine makes: Task instances with unique ids, retries >= 0."""
    tasks = list(tasks)
    if not isinstance(retries, int) or retries < 0:
        raise UsageError(f"--retries must be 0 or more, not {retries}")
    if not all(isinstance(t, Task) for t in tasks):
        raise UsageError("an engine runs jobs.batch_engine.Task objects")
    seen: set[str] = set()
    for task in tasks:
        if task.task_id in seen:
            raise UsageError(f"two tasks are named {task.task_id!r}: task ids must be unique within a batch")
        seen.add(task.task_id)
    return tasks


def _failed(task: Task, error: str, attempts: int, seconds: float = 0.0) -> TaskResult:
    return TaskResult(task.task_id, "failed", round(seconds, 3), None, None, error, attempts)


class LocalEngine:
    """The tasks in a process pool on this machine (module docstring: spawn, retries, dead workers)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise UsageError(f"--workers must be at least 1, not {workers}")
        self.workers = workers or os.cpu_count() or 1

    def run(self, tasks: Sequence[Task], *, worker: Callable[[Task], TaskResult] = run_task, retries: int = 1,
            on_result: Callable[[TaskResult], None] | None = None) -> list[TaskResult]:
        tasks = check_tasks(tasks, retries)
        state = _RunState(tasks, retries, on_result)
        with tempfile.TemporaryDirectory(prefix="couch-batch-marks-") as marks:
            while state.waiting:
                self._pool_round(state, worker, Path(marks))
        return [result for result in state.results if result is not None]

    def _pool_round(self, state: _RunState, worker: Callable[[Task], TaskResult], marks: Path) -> None:
        """Run the waiting tasks on one fresh pool until they are all finished or the pool breaks; after
        a break the unfinished ones wait again (the culprit with one more attempt counted)."""
        for stale in marks.iterdir():
            stale.unlink()
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(state.waiting)),
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=(str(marks),))
        futures: dict[Future, int] = {}
        broken: list[int] = []  # in the pool when it broke: the culprit is among them
        again: list[int] = []  # failed with retries left, after the pool broke: to run on the next one
        try:
            def submit(index: int) -> None:
                if broken:
                    again.append(index)
                    return
                state.started[index] = time.perf_counter()
                try:
                    futures[pool.submit(_run_marked, worker, state.tasks[index], str(index))] = index
                except (BrokenProcessPool, RuntimeError):  # broke before its future told us
                    again.append(index)

            while state.waiting:
                submit(state.waiting.popleft())
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for future in done:
                    index = futures.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        broken.append(index)
                        continue
                    except (Exception, SystemExit) as error:  # noqa: BLE001 - a worker that raised, or was not sent
                        result = _failed(state.tasks[index], error_sentence(error), 1,
                                         time.perf_counter() - state.started[index])
                    if state.finish(index, result):
                        submit(index)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # after a break: every worker stopped and reaped
        state.waiting.extend(again)
        if broken:
            state.after_break(broken, marks)


class _RunState:
    """The bookkeeping of one LocalEngine.run: attempts, results, what waits to run."""

    def __init__(self, tasks: list[Task], retries: int, on_result: Callable[[TaskResult], None] | None) -> None:
        self.tasks, self.retries, self.on_result = tasks, retries, on_result
        self.attempts = [0] * len(tasks)
        self.results: list[TaskResult | None] = [None] * len(tasks)
        self.started = [0.0] * len(tasks)
        self.waiting: deque[int] = deque(range(len(tasks)))

    def finish(self, index: int, result: TaskResult) -> bool:
        """Record an attempt's result; True when the task should run again (failed, retries left)."""
        self.attempts[index] += 1
        if result.status == "failed" and self.attempts[index] <= self.retries:
            return True
        self._final(index, replace(result, attempts=self.attempts[index]))
        return False

    def _final(self, index: int, result: TaskResult) -> None:
        self.results[index] = result
        if self.on_result is not None:
            self.on_result(result)

    def after_break(self, unfinished: list[int], marks: Path) -> None:
        """The pool broke: count an attempt for the task(s) whose worker died (module docstring), and
        put every unfinished task back in line, in the tasks' order."""
        running = {i for i in unfinished if (marks / f"{i}.running").exists()}
        stopped = {i for i in unfinished if (marks / f"{i}.terminated").exists()}
        culprits = running or stopped or set(unfinished)
        for index in sorted(set(unfinished)):
            if index in culprits:
                self.attempts[index] += 1
                if self.attempts[index] > self.retries:
                    self._final(index, _failed(self.tasks[index], WORKER_DIED, self.attempts[index],
                                               time.perf_counter() - self.started[index]))
                    continue
            self.waiting.append(index)
