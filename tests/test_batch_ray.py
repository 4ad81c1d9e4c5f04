"""The Ray engine of `batch` (jobs.batch_ray) on a local Ray cluster of 2 CPUs that the tests start and
stop: results in task order, a worker process killed mid-run retried, a failing task reported while the
others finish, a cluster already running left running, and `batch convert --engine ray` writing the
same bytes as the process pool."""
from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray", reason="Ray is an optional extra (pip install -e '.[ray]'): the ray engine is not tested")

from core.errors import UsageError
from jobs.batch_engine import WORKER_DIED, Task, TaskResult
from jobs.batch_ray import RayEngine, start_local_cluster

CPUS = 2
ROOT = Path(__file__).resolve().parent.parent
# A cluster that outlives the engine: another process starts it, prints its address, and stops it when
# its stdin closes.
HOLDER = ("import sys, ray; from jobs.batch_ray import start_local_cluster; start_local_cluster(ray, 2); "
          "print(ray.get_runtime_context().gcs_address, flush=True); sys.stdin.read()")


# Workers: module level, so that the Ray workers import them from tests.test_batch_ray as they would run_task.

def logging_worker(task: Task) -> TaskResult:
    """Sleeps options["sleep"] s and logs when it ran (start and end, in its own file under options["log"])."""
    started = time.time()
    time.sleep(task.options.get("sleep", 0.0))
    Path(task.options["log"], task.task_id).write_text(f"{started} {time.time()} {os.getpid()}")
    return TaskResult(task.task_id, "done", time.time() - started, None, task.output, None, 1)


def dies_once_worker(task: Task) -> TaskResult:
    """Its process dies half-way through the first attempt at a task marked "dies" (os._exit: no
    exception, no result: what a kill, a segfault or the OOM killer leaves)."""
    marker = Path(task.options["log"], f"{task.task_id}.attempted")
    if task.options.get("dies") and not marker.exists():
        marker.touch()
        time.sleep(0.2)
        os._exit(9)
    return TaskResult(task.task_id, "done", 0.0, None, task.output, None, 1)


def failing_worker(task: Task) -> TaskResult:
    """Fails a task marked "fails" on every attempt (counting them in a file), as run_task reports a corrupt input;
    one marked "raises" raises instead (a worker that breaks the never-raise contract)."""
    with Path(task.options["log"], f"{task.task_id}.attempts").open("a") as counts:
        counts.write("x")
    if task.options.get("raises"):
        raise RuntimeError("the worker raised")
    if task.options.get("fails"):
        return TaskResult(task.task_id, "failed", 0.0, None, None, "InputError: in.bvh: not a BVH file", 1)
    return TaskResult(task.task_id, "done", 0.0, None, task.output, None, 1)


def _tasks(log: Path, count: int, **per_task) -> list[Task]:
    """``count`` tasks t0.. ; per_task maps an option to the task indices that get it set (or a list of values)."""
    tasks = []
    for i in range(count):
        options = {"log": str(log)}
        for option, value in per_task.items():
            if isinstance(value, list):
                options[option] = value[i]
            elif i in value:
                options[option] = True
        tasks.append(Task(f"t{i}", "convert", (str(log / f"in{i}"),), str(log / f"out{i}"), options))
    return tasks


def _intervals(log: Path, tasks: list[Task]) -> list[tuple[float, float]]:
    return [tuple(map(float, (log / t.task_id).read_text().split()[:2])) for t in tasks]


def _most_at_once(intervals: list[tuple[float, float]]) -> int:
    events = sorted([(start, 1) for start, _ in intervals] + [(end, -1) for _, end in intervals])
    running = most = 0
    for _, step in events:
        running += step
        most = max(most, running)
    return most


def test_without_an_address_the_engine_starts_a_local_cluster_and_stops_it_at_the_end(tmp_path):
    import ray

    assert not ray.is_initialized(), "another test left this process connected to Ray"
    tasks = _tasks(tmp_path, 3, sleep=[0.0, 0.0, 0.0])
    results = RayEngine(workers=CPUS).run(tasks, worker=logging_worker)
    assert [r.task_id for r in results] == ["t0", "t1", "t2"]
    assert [r.status for r in results] == ["done"] * 3
    assert os.getpid() not in {int((tmp_path / t.task_id).read_text().split()[2]) for t in tasks}
    assert not ray.is_initialized()


def test_an_address_where_no_cluster_listens_is_a_usage_error_at_once():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # free once the probe is closed
    started = time.perf_counter()
    with pytest.raises(UsageError, match=f"--address 127.0.0.1:{port}: no Ray cluster answers there"):
        RayEngine(address=f"127.0.0.1:{port}").run(_tasks(Path("/nonexistent"), 1), worker=logging_worker)
    assert time.perf_counter() - started < 10, "Ray's own retries (minutes) were not cut short"
    with pytest.raises(UsageError, match="HOST:PORT"):
        RayEngine(address="headnode")


def test_with_an_address_the_engine_joins_that_cluster_and_leaves_it_running(tmp_path):
    import ray

    assert not ray.is_initialized(), "another test left this process connected to Ray"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        address = holder.stdout.readline().strip()
        assert address.startswith("127.0.0.1:"), address
        first = RayEngine(address=address, workers=CPUS).run(_tasks(tmp_path, 2, sleep=[0.0, 0.0]),
                                                             worker=logging_worker)
        assert not ray.is_initialized()
        again = RayEngine(address=address).run(_tasks(tmp_path, 2, sleep=[0.0, 0.0]), worker=logging_worker)
        assert [r.status for r in first + again] == ["done"] * 4
        assert holder.poll() is None
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)


@pytest.fixture(scope="module")
def cluster():
    """One local cluster for the tests below (Ray takes seconds to start); this process stays connected,
    so the engine under test uses that connection and must leave it open."""
    import ray

    start_local_cluster(ray, CPUS)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_the_local_cluster_listens_on_loopback_only(cluster):
    assert cluster.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    assert {node["NodeManagerAddress"] for node in cluster.nodes()} == {"127.0.0.1"}


def test_results_come_back_in_task_order_while_on_result_sees_them_as_they_end(cluster, tmp_path):
    # both worker processes up first: on a loaded machine the second one started after the first had run
    # every task, and the tasks ran one at a time for that reason alone (seen once in a fresh-clone run)
    warm = tmp_path / "warm-up"
    warm.mkdir()
    RayEngine(workers=CPUS).run(_tasks(warm, CPUS, sleep=[0.5] * CPUS), worker=logging_worker)
    tasks = _tasks(tmp_path, 5, sleep=[1.2, 0.0, 0.0, 0.0, 0.0])
    ended = []
    results = RayEngine(workers=CPUS).run(tasks, worker=logging_worker, on_result=ended.append)
    assert [r.task_id for r in results] == [t.task_id for t in tasks]
    assert [r.output for r in results] == [t.output for t in tasks]
    assert all(r.status == "done" and r.attempts == 1 for r in results)
    assert sorted(r.task_id for r in ended) == sorted(t.task_id for t in tasks)
    assert ended[-1].task_id == "t0", "the long first task ended last, yet on_result did not see it last"
    assert _most_at_once(_intervals(tmp_path, tasks)) == CPUS


def test_workers_caps_the_tasks_running_at_once_below_the_cluster_size(cluster, tmp_path):
    tasks = _tasks(tmp_path, 3, sleep=[0.3, 0.3, 0.3])
    results = RayEngine(workers=1).run(tasks, worker=logging_worker)
    assert [r.status for r in results] == ["done"] * 3
    assert _most_at_once(_intervals(tmp_path, tasks)) == 1


def test_a_task_whose_worker_process_is_killed_mid_run_is_retried_and_succeeds(cluster, tmp_path):
    tasks = _tasks(tmp_path, 3, dies={1})
    results = RayEngine(workers=CPUS).run(tasks, worker=dies_once_worker, retries=1)
    assert [r.status for r in results] == ["done"] * 3
    assert [r.attempts for r in results] == [1, 2, 1]
    assert (tmp_path / "t1.attempted").exists()


def test_a_killed_worker_without_retries_left_is_reported_failed_and_the_others_finish(cluster, tmp_path):
    tasks = _tasks(tmp_path, 3, dies={0})
    results = RayEngine(workers=CPUS).run(tasks, worker=dies_once_worker, retries=0)
    assert [r.status for r in results] == ["failed", "done", "done"]
    assert results[0].error == WORKER_DIED, "the same sentence as the local engine's"
    assert results[0].attempts == 1 and results[0].output is None


def test_a_failing_task_is_reported_with_its_error_after_its_retries_while_the_others_finish(cluster, tmp_path):
    tasks = _tasks(tmp_path, 4, fails={1}, raises={2})
    ended = []
    results = RayEngine(workers=CPUS).run(tasks, worker=failing_worker, retries=2, on_result=ended.append)
    assert [r.status for r in results] == ["done", "failed", "failed", "done"]
    assert results[1].error == "InputError: in.bvh: not a BVH file"
    assert results[2].error == "RuntimeError: the worker raised"
    assert [r.attempts for r in results] == [1, 3, 3, 1]
    assert [len((tmp_path / f"t{i}.attempts").read_text()) for i in range(4)] == [1, 3, 3, 1]
    assert len(ended) == 4, "on_result is called once per task, not once per attempt"


def test_a_cluster_this_process_is_connected_to_is_left_running_after_the_run(cluster, tmp_path):
    RayEngine(workers=CPUS).run(_tasks(tmp_path, 2, sleep=[0.0, 0.0]), worker=logging_worker)
    assert cluster.is_initialized()
    assert cluster.get(cluster.put("still here")) == "still here"


def _bvh_inputs(folder: Path, count: int) -> Path:
    from body.motion import Motion, save_motion
    from body.skeleton import forward_kinematics, skeleton_from_height
    from jobs.convert import convert_file

    folder.mkdir()
    for i in range(count):
        rng = np.random.default_rng(i)
        poses, trans = rng.normal(0, 0.3, (20, 72)), rng.normal(size=(20, 3))
        joints = np.array(forward_kinematics(skeleton_from_height(1.7 + 0.05 * i), poses, trans).positions)
        save_motion(Motion(poses=poses, trans=trans, joints=joints, time=np.arange(20) / 30.0, source="test"),
                    folder / f"take{i}.npz")
        convert_file(folder / f"take{i}.npz", folder / f"take{i}.bvh")
        (folder / f"take{i}.npz").unlink()
    return folder


@pytest.mark.skipif(importlib.util.find_spec("jobs.batch") is None, reason="jobs/batch.py (the batch job) not written yet")
def test_batch_convert_on_ray_writes_the_same_bytes_as_the_process_pool(cluster, tmp_path):
    import cli

    inputs = _bvh_inputs(tmp_path / "in", 3)
    outputs = {}
    for engine in ("local", "ray"):
        out = tmp_path / engine
        code = cli.main(["batch", "convert", "--in", str(inputs), "--out", str(out), "--engine", engine,
                         "--workers", str(CPUS), "--to", "npz"])
        assert code == 0
        outputs[engine] = {p.name: p.read_bytes() for p in sorted(out.glob("*.npz"))}
    assert sorted(outputs["ray"]) == ["take0.npz", "take1.npz", "take2.npz"]
    assert outputs["ray"] == outputs["local"]
