"""Throughput of ``batch`` (issue 15) on this machine; prints one JSON object.

- ``batch fuse`` on --captures simulated captures of --seconds each (jobs.demo.write_demo_capture: the
  folder layout ``batch fuse`` reads), run through ``cli.main`` as a person runs it, for each engine and
  workers 1 and 2: sessions per minute of wall time (the Ray figure includes starting and stopping its
  local cluster, the pool's its spawning; every run into a fresh --out, so nothing is skipped), with
  the tasks' own seconds and peak memory from batch_summary.json;
- the engines' cost per task: no-op tasks through LocalEngine and RayEngine (on a cluster already
  started) at 2 workers, 10 and then --noop-tasks + 10 of them: the slope is the wall time each extra
  task costs, beyond its (zero) work, and times the workers the worker-seconds it occupies; the
  intercept is the fixed cost of a run (the pool spawning its processes);
- the local Ray cluster's start-up (ray.init to the first task's result) and shut-down;
- one fuse task's seconds, peak memory and data (its input files and what ``batch fuse`` writes for it)
  against the capture's length (--seconds and --long-seconds): per minute of capture and fixed per
  task, the numbers a cluster's cores, network and disks must carry (README "Scaling").
Usage: python benchmarks/batch.py [--captures 6] [--seconds 10] [--noop-tasks 200] [--long-seconds 120]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import cpu_name
from jobs.batch_engine import Task, TaskResult  # light: the pool's spawned workers import this file too

WORKER_COUNTS = (1, 2)
ENGINES = ("local", "ray")
OVERHEAD_WORKERS = 2
BASE_NOOP_TASKS = 10
REPEATS = 3


def _memory_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024 ** 2, 1)
    except (OSError, ValueError):
        pass
    return None


def noop_worker(task: Task) -> TaskResult:
    """A task with no work: what is left of its time is the engine's."""
    return TaskResult(task.task_id, "done", 0.0, None, task.output, None, 1)


def make_captures(folder: Path, count: int, seconds: float) -> None:
    """``count`` simulated capture folders of ``seconds`` each in ``folder`` (the layout `batch fuse` reads)."""
    from jobs.demo import write_demo_capture

    for i in range(count):
        write_demo_capture(folder / f"capture{i:02d}", seconds, seed=i)


def fuse_throughput(captures: Path, scratch: Path, engine: str, workers: int, count: int) -> dict:
    import cli

    out = scratch / f"fused-{engine}-{workers}"
    load_before = os.getloadavg()[0]
    quiet = io.StringIO()
    started = time.perf_counter()
    with contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
        code = cli.main(["batch", "fuse", "--in", str(captures), "--out", str(out), "--engine", engine,
                         "--workers", str(workers)])
    wall = time.perf_counter() - started
    summary = json.loads((out / "batch_summary.json").read_text())
    tasks = summary["tasks"]
    done = sum(t["status"] == "done" for t in tasks)
    rss = [t["peak_rss_mb"] for t in tasks if t["peak_rss_mb"] is not None]
    return {"engine": engine, "workers": workers, "exit_code": code, "sessions": count, "done": done,
            "wall_s": round(wall, 2), "sessions_per_minute": round(done * 60 / wall, 2),
            "task_seconds_mean": round(sum(t["seconds"] for t in tasks) / len(tasks), 2),
            "task_seconds_max": round(max(t["seconds"] for t in tasks), 2),
            "peak_rss_mb_max": max(rss) if rss else None,
            "load_average_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)]}


def _noop_tasks(scratch: Path, count: int) -> list[Task]:
    return [Task(f"noop{i}", "convert", (), str(scratch / f"noop{i}"), {}) for i in range(count)]


def per_task_cost(engine, scratch: Path, extra: int) -> dict:
    """Wall time of BASE_NOOP_TASKS no-op tasks, then of BASE_NOOP_TASKS + extra (the best of REPEATS runs
    each: the least disturbed by whatever else the machine runs): slope and intercept."""
    engine.run(_noop_tasks(scratch, BASE_NOOP_TASKS), worker=noop_worker)  # warm: workers started, imports done
    walls = {}
    for count in (BASE_NOOP_TASKS, BASE_NOOP_TASKS + extra):
        best = float("inf")
        for _ in range(REPEATS):
            started = time.perf_counter()
            results = engine.run(_noop_tasks(scratch, count), worker=noop_worker)
            best = min(best, time.perf_counter() - started)
            assert all(r.status == "done" for r in results), results
        walls[count] = best
    slope = (walls[BASE_NOOP_TASKS + extra] - walls[BASE_NOOP_TASKS]) / extra
    intercept = walls[BASE_NOOP_TASKS] - slope * BASE_NOOP_TASKS
    return {"engine": engine.name, "workers": OVERHEAD_WORKERS,
            "wall_s": {str(k): round(v, 3) for k, v in walls.items()},
            "wall_s_per_task": round(slope, 4), "worker_s_per_task": round(slope * OVERHEAD_WORKERS, 4),
            "fixed_s_per_run": round(intercept, 3),
            "mean_wall_s_per_task": round(walls[BASE_NOOP_TASKS + extra] / (BASE_NOOP_TASKS + extra), 4)}


def ray_costs(scratch: Path, extra: int) -> tuple[dict, dict]:
    """The local cluster's start-up and shut-down, and the per-task cost on it (one cluster for both)."""
    import ray

    from jobs.batch_ray import RayEngine, start_local_cluster

    started = time.perf_counter()
    start_local_cluster(ray, OVERHEAD_WORKERS)
    initialised = time.perf_counter()
    try:
        ray.get(ray.remote(num_cpus=1)(noop_worker).remote(_noop_tasks(scratch, 1)[0]))
        first = time.perf_counter()
        cost = per_task_cost(RayEngine(workers=OVERHEAD_WORKERS), scratch, extra)
    finally:
        stopping = time.perf_counter()
        ray.shutdown()
        stopped = time.perf_counter()
    return cost, {"cpus": OVERHEAD_WORKERS, "init_s": round(initialised - started, 2),
                  "first_task_s": round(first - initialised, 2),
                  "start_to_first_result_s": round(first - started, 2), "shutdown_s": round(stopped - stopping, 2)}


def fuse_cost_by_length(scratch: Path, short_s: float, long_s: float) -> dict:
    """One task's seconds against the capture's length: `batch fuse --workers 1` on a warm-up capture, then
    one of ``short_s`` and one of ``long_s`` (the warm-up takes the worker's imports): the seconds per
    minute of capture and the fixed seconds per task (reading, the report, the plots)."""
    import cli

    folder = scratch / "by-length"
    from jobs.demo import write_demo_capture

    for seed, (name, seconds) in enumerate((("a-warm-up", short_s), ("b-short", short_s), ("c-long", long_s))):
        write_demo_capture(folder / name, seconds, seed=seed)
    out = scratch / "by-length-out"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        cli.main(["batch", "fuse", "--in", str(folder), "--out", str(out), "--engine", "local", "--workers", "1"])
    tasks = {t["task_id"]: t for t in json.loads((out / "batch_summary.json").read_text())["tasks"]}
    short, long = tasks["b-short"]["seconds"], tasks["c-long"]["seconds"]
    per_minute = (long - short) / (long_s - short_s) * 60
    return {"capture_seconds": [short_s, long_s], "task_seconds": [short, long],
            "first_task_in_a_worker_s": tasks["a-warm-up"]["seconds"],
            "s_per_capture_minute": round(per_minute, 2), "fixed_s_per_task": round(short - per_minute * short_s / 60, 2),
            "peak_rss_mb": [tasks["b-short"]["peak_rss_mb"], tasks["c-long"]["peak_rss_mb"]],
            "sizes": data_sizes(folder / "b-short", out / "b-short", folder / "c-long", out / "c-long",
                                long_s - short_s)}


def _sizes(folder: Path) -> dict[str, int]:
    return {p.relative_to(folder).as_posix(): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}


def data_sizes(short_in: Path, short_out: Path, long_in: Path, long_out: Path, extra_s: float) -> dict:
    """What a capture's files weigh: per minute of capture (from the difference between a long and a
    short capture) and fixed per capture (the short one's size less its minutes' share), in and out."""
    mb = 1e6
    figures = {}
    for side, short, long in (("in", _sizes(short_in), _sizes(long_in)), ("out", _sizes(short_out), _sizes(long_out))):
        per_minute = {name: (long[name] - short.get(name, 0)) / extra_s * 60 / mb for name in long}
        figures[f"{side}_mb_per_capture_minute"] = round(sum(per_minute.values()), 3)
        figures[f"{side}_mb_of_a_short_capture"] = round(sum(short.values()) / mb, 3)
        figures[f"{side}_files_mb_per_capture_minute"] = {k: round(v, 3) for k, v in per_minute.items()}
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each simulated capture")
    parser.add_argument("--noop-tasks", type=int, default=200, help="extra no-op tasks for the per-task cost")
    parser.add_argument("--long-seconds", type=float, default=120.0, help="the long capture of the cost by length")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="couch-bench-batch-") as folder:
        out = measure(Path(folder), args)
    print(json.dumps(out, indent=2))


def measure(scratch: Path, args) -> dict:
    from jobs.batch_engine import LocalEngine
    from jobs.batch_ray import ray_available

    made = time.perf_counter()
    make_captures(scratch / "captures", args.captures, args.seconds)
    made = time.perf_counter() - made
    engines = [e for e in ENGINES if e != "ray" or ray_available()]
    runs = [fuse_throughput(scratch / "captures", scratch, engine, workers, args.captures)
            for engine in engines for workers in WORKER_COUNTS]
    costs = [per_task_cost(LocalEngine(OVERHEAD_WORKERS), scratch, args.noop_tasks)]
    startup = None
    if "ray" in engines:
        ray_cost, startup = ray_costs(scratch, args.noop_tasks)
        costs.append(ray_cost)
    by_length = fuse_cost_by_length(scratch, args.seconds, args.long_seconds)
    return {"benchmark": "batch", "machine": f"{cpu_name()}, {os.cpu_count()} cores, {_memory_gb()} GB",
            "note": "wall times on a shared machine: load_average_before_after shows what else ran",
            "ray": _ray_version(), "captures": args.captures, "capture_seconds": args.seconds,
            "captures_written_s": round(made, 2), "fuse": runs, "per_task_cost": costs, "ray_cluster": startup,
            "fuse_cost_by_length": by_length}


def _ray_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("ray")
    except Exception:  # noqa: BLE001 - absent or unreadable: the ray figures are left out
        return None


if __name__ == "__main__":
    main()
