"""The Ray engine of ``batch`` (``--engine ray``): the same tasks as the process pool, run by Ray on one
machine or on a cluster of many.

``RayEngine(address=None)`` starts a private Ray cluster on this machine for the length of ``run``
(``workers`` CPUs, no dashboard, every socket on 127.0.0.1) and stops it at the end, even on an error.
``RayEngine(address="HOST:PORT")`` joins a cluster that is already running (``ray start --head`` on
one machine, ``ray start --address HOST:PORT`` on the others) and leaves it running. A process that
is already connected to Ray (a notebook, a test) keeps its connection: the engine uses it as is.

Nothing is uploaded: Ray's ``working_dir``/``py_modules`` would copy the repository into the cluster's
object store; instead the workers get this repository's root on their PYTHONPATH (and the editable
install does the same), so on a cluster of several machines the repository (or the installed package)
must lie at the same path on each, as the data paths must.

Retries are ours, not Ray's (``max_retries=0``): a worker process that died (killed, segfault, out of
memory, its machine lost) and a TaskResult that says "failed" are both run again, up to ``retries``
more times, so ``TaskResult.attempts`` counts every attempt and one budget covers both causes.

``ray`` is an optional dependency (the ``ray`` extra): it is imported only when the engine runs.
"""
from __future__ import annotations

import importlib.util
import ipaddress
import os
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from core.errors import UsageError
from jobs.batch_engine import WORKER_DIED, Task, TaskResult, check_tasks, error_sentence, run_task

REPOSITORY_ROOT = Path(__file__).resolve().parent.parent
INSTALL_HINT = "pip install ray (or pip install -e '.[ray]')"
CONNECT_TIMEOUT_S = 5.0


def ray_available() -> bool:
    """Whether the optional ``ray`` package is installed (without importing it: that takes a second)."""
    return importlib.util.find_spec("ray") is not None


def import_ray() -> Any:
    """The ``ray`` module, or a UsageError that says how to install it."""
    if not ray_available():
        raise UsageError(f"the ray engine needs the ray package: {INSTALL_HINT}")
    import ray

    return ray


def worker_environment() -> dict[str, Any]:
    """Ray's runtime_env for our tasks: this repository importable in every worker, nothing uploaded.

    Ray puts the driver's script folder and working folder on the workers' path, which is not the
    repository under pytest or when ``cli.py`` runs from elsewhere; PYTHONPATH is, wherever it runs."""
    paths = [str(REPOSITORY_ROOT)]
    inherited = os.environ.get("PYTHONPATH")
    if inherited:
        paths.append(inherited)
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}


@contextmanager
def _loopback_node(ray: Any) -> Iterator[None]:
    """Make Ray take 127.0.0.1 as this node's address during ``ray.init`` (a private cluster starting,
    or this driver joining one on loopback).

    Ray resolves 127.0.0.1 (even as ``_node_ip_address``, even in an address to join) to the machine's
    reachable address, and then listens on every interface; its servers listen on loopback only when
    the node address is 127.0.0.1, which Ray chooses itself only where clusters are off
    (``ENABLE_RAY_CLUSTER``, from the RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER switch, read at import; the
    module attribute is read at each call). A private cluster needs no network."""
    from ray._private import ray_constants

    if not hasattr(ray_constants, "ENABLE_RAY_CLUSTER"):  # a Ray without the switch: its own choice
        yield  # (tests/test_batch_ray.py checks that the cluster listens on loopback)
        return
    before = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before


def start_local_cluster(ray: Any, workers: int | None) -> None:
    """Start a private Ray cluster on this machine with ``workers`` CPUs (all of them when None) and
    connect to it; ``ray.shutdown()`` stops it. ``address="local"``: never join another one found on
    the machine (Ray's default would attach to the last cluster started here, someone else's)."""
    with _loopback_node(ray):
        ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False,
                 runtime_env=worker_environment(), logging_level="WARNING")


def split_address(address: str) -> tuple[str, int] | None:
    """(host, port) of a Ray head node's HOST:PORT; None for the addresses Ray resolves itself: a Ray
    Client address (ray://HOST:PORT) and "auto" (the cluster ``ray start`` left on this machine)."""
    if "://" in address or address == "auto":
        return None
    host, _, port = address.strip().rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--address {address}: give HOST:PORT of the Ray head node (ray start --head prints it)")
    return host.strip("[]"), int(port)


def check_cluster_answers(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """UsageError unless something listens at ``address``: Ray itself retries an address where nothing
    listens for minutes before it gives up."""
    where = split_address(address)
    if where is None:
        return
    try:
        socket.create_connection(where, timeout=timeout_s).close()
    except OSError as error:
        raise UsageError(f"--address {address}: no Ray cluster answers there ({error.strerror or error})") from None


def on_loopback(address: str) -> bool:
    """Whether ``address`` (HOST:PORT) is this machine's loopback, where a private cluster listens."""
    where = split_address(address)
    if where is None:
        return False
    if where[0] == "localhost":
        return True
    try:
        return ipaddress.ip_address(where[0]).is_loopback
    except ValueError:
        return False


def _attempt(worker: Callable[[Task], TaskResult], task: Task) -> TaskResult:
    """One attempt at one task, in a Ray worker process (module level: Ray ships it by reference)."""
    return worker(task)


def _error_sentence(error: BaseException) -> str:
    """One sentence for an attempt that gave no TaskResult: the worker raised (RayTaskError, which
    carries the exception as ``cause``) or its process died, said as the local engine says it."""
    if type(error).__name__ == "WorkerCrashedError":
        return WORKER_DIED
    cause = getattr(error, "cause", None)
    return error_sentence(cause if isinstance(cause, BaseException) else error)


@dataclass(frozen=True)
class _Running:
    index: int
    started: float


class RayEngine:
    """Runs batch tasks with Ray (see the module's docstring for clusters, paths and retries).

    ``workers``: at most this many tasks at once (one CPU each); for a local cluster also its size.
    None: as many as the cluster has CPUs."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        if workers is not None and workers < 1:
            raise UsageError(f"--workers must be at least 1, not {workers}")
        if address is not None:
            split_address(address)  # a malformed address refused before any work
        self.address = address
        self.workers = workers

    @contextmanager
    def _connected(self, ray: Any) -> Iterator[None]:
        if ray.is_initialized():  # this process's own connection: not ours to close
            yield
            return
        if self.address is None:
            start_local_cluster(ray, self.workers)
        else:
            check_cluster_answers(self.address)
            # a cluster on loopback (one started by start_local_cluster): this driver must take 127.0.0.1
            # too, or Ray rewrites the address to the machine's own and waits there for ever
            loopback = _loopback_node(ray) if on_loopback(self.address) else nullcontext()
            try:
                with loopback:
                    ray.init(address=self.address, log_to_driver=False, runtime_env=worker_environment(),
                             logging_level="WARNING")
            except ConnectionError as error:
                raise UsageError(f"--address {self.address}: no Ray cluster answers there ({error})") from None
        try:
            yield
        finally:
            ray.shutdown()  # stops a cluster we started; for an existing one it only disconnects

    def run(self, tasks: Sequence[Task], *, worker: Callable[[Task], TaskResult] = run_task, retries: int = 1,
            on_result: Callable[[TaskResult], None] | None = None) -> list[TaskResult]:
        tasks = check_tasks(tasks, retries)
        if not tasks:
            return []
        ray = import_ray()
        with self._connected(ray):
            return self._run_connected(ray, tasks, worker, retries, on_result)

    def _run_connected(self, ray: Any, tasks: list[Task], worker: Callable[[Task], TaskResult], retries: int,
                       on_result: Callable[[TaskResult], None] | None) -> list[TaskResult]:
        remote = ray.remote(num_cpus=1, max_retries=0, retry_exceptions=False)(_attempt)
        worker_ref = ray.put(worker)  # shipped once, not with every task
        limit = self.workers or len(tasks)
        results: list[TaskResult | None] = [None] * len(tasks)
        attempts = [0] * len(tasks)
        waiting = deque(range(len(tasks)))
        running: dict[Any, _Running] = {}
        try:
            while waiting or running:
                while waiting and len(running) < limit:
                    index = waiting.popleft()
                    attempts[index] += 1
                    running[remote.remote(worker_ref, tasks[index])] = _Running(index, time.perf_counter())
                finished, _ = ray.wait(list(running), num_returns=1)
                for ref in finished:
                    attempt = running.pop(ref)
                    result = self._collect(ray, ref, tasks[attempt.index], attempt.started, attempts[attempt.index])
                    if result.status == "failed" and attempts[attempt.index] <= retries:
                        waiting.appendleft(attempt.index)  # again, before the tasks not yet tried
                        continue
                    results[attempt.index] = result
                    if on_result is not None:
                        on_result(result)
        finally:
            for ref in running:  # interrupted (Ctrl-C, an error in on_result): leave nothing running
                ray.cancel(ref, force=True)
        return [result for result in results if result is not None]

    @staticmethod
    def _collect(ray: Any, ref: Any, task: Task, started: float, attempts: int) -> TaskResult:
        try:
            result = ray.get(ref)
        except Exception as error:  # noqa: BLE001 - a worker that raised, died or was lost with its machine
            return TaskResult(task.task_id, "failed", round(time.perf_counter() - started, 3), None, None,
                              _error_sentence(error), attempts)
        return replace(result, attempts=attempts)
