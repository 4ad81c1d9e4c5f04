"""`batch`: the jobs run per input on the local process pool give the single commands' outputs; a
corrupt input fails alone; re-runs skip what is up to date; a dead worker's task is retried; the
engine choice and the list files."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import cli
from core.errors import InputError, UsageError
from jobs.batch import capture_files, input_digests, plan_convert
from jobs.batch_engine import WORKER_DIED, LocalEngine, Task, TaskResult

WORKERS = "2"


def _motion(seed: int, frames: int = 25):
    from body.motion import Motion
    from body.skeleton import forward_kinematics, skeleton_from_height

    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.4, (frames, 72))
    trans = rng.normal(size=(frames, 3))
    joints = forward_kinematics(skeleton_from_height(1.8), poses, trans).positions
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=np.arange(frames) / 30.0, source="test")


def _save(motion, path: Path) -> None:
    from body.motion import save_motion

    save_motion(motion, path)


def _takes(folder: Path, count: int = 3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(count):
        _save(_motion(k), folder / f"take{k}.npz")
    (folder / "notes.md").write_text("not an input\n")
    return folder


def _batch(*argv: str) -> int:
    return cli.main(["batch", *argv])


def _summary(out: Path) -> dict:
    return json.loads((out / "batch_summary.json").read_text())


def _statuses(out: Path) -> dict[str, str]:
    return {t["task_id"]: t["status"] for t in _summary(out)["tasks"]}


def _mtimes(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in out.iterdir() if not p.name.startswith("batch_")}


def _assert_npz_equal(a: Path, b: Path) -> None:
    with np.load(a, allow_pickle=False) as x, np.load(b, allow_pickle=False) as y:
        assert sorted(x.files) == sorted(y.files)
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"{a.name}: {key}")


def _assert_close(a, b, where: str = "") -> None:
    """JSON values equal, numbers within a relative 1e-6 (torch's sums may differ in the last bits between
    a one-thread worker and this process)."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert sorted(a) == sorted(b), where
        for key in a:
            _assert_close(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            _assert_close(x, y, f"{where}[{k}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-6), where
    else:
        assert a == b, where


# ---- convert ---------------------------------------------------------------------------------------------------
def test_batch_convert_writes_byte_for_byte_what_convert_writes_for_each_file(tmp_path, capsys):
    takes = _takes(tmp_path / "takes")
    assert _batch("convert", "--in", str(takes), "--out", str(tmp_path / "out"), "--to", "bvh", "--unit", "m",
                  "--workers", WORKERS) == 0
    assert "[3/3]" in capsys.readouterr().err  # a plain progress line per task when stderr is no terminal
    for k in range(3):
        single = tmp_path / f"single{k}.bvh"
        assert cli.main(["convert", str(takes / f"take{k}.npz"), str(single), "--unit", "m"]) == 0
        assert (tmp_path / "out" / f"take{k}.bvh").read_bytes() == single.read_bytes()
    assert sorted(_statuses(tmp_path / "out")) == ["take0.npz", "take1.npz", "take2.npz"]  # notes.md is no input


def test_a_corrupt_input_is_reported_failed_with_its_error_while_the_others_finish(tmp_path, capsys):
    takes = _takes(tmp_path / "takes")
    (takes / "broken.npz").write_bytes((takes / "take0.npz").read_bytes()[:200])  # a truncated npz
    out = tmp_path / "out"
    assert _batch("convert", "--in", str(takes), "--out", str(out), "--to", "npz", "--workers", WORKERS) == 1
    summary = _summary(out)
    broken = next(t for t in summary["tasks"] if t["task_id"] == "broken.npz")
    assert broken["status"] == "failed" and broken["attempts"] == 2  # --retries 1: tried twice
    assert "broken.npz" in broken["error"] and broken["error"].startswith("InputError")
    assert summary["totals"] == {**summary["totals"], "tasks": 4, "done": 3, "failed": 1, "skipped": 0}
    assert all((out / f"take{k}.npz").is_file() for k in range(3)) and not (out / "broken.npz").exists()
    assert all(t["peak_rss_mb"] > 10 for t in summary["tasks"] if t["status"] == "done")
    assert sorted(json.loads((out / "batch_manifest.json").read_text())["outputs"]) == [
        "take0.npz", "take1.npz", "take2.npz"]  # an entry per done task, none for the failed one
    assert "failed broken.npz: InputError" in capsys.readouterr().err


def test_a_rerun_skips_everything_and_a_changed_input_redoes_only_that_one(tmp_path):
    takes, out = _takes(tmp_path / "takes"), tmp_path / "out"
    argv = ("convert", "--in", str(takes), "--out", str(out), "--to", "csv", "--workers", "1")
    assert _batch(*argv) == 0
    before = _mtimes(out)
    time.sleep(0.01)
    os.utime(takes / "take0.npz")  # a new modification time, the same content: still up to date
    assert _batch(*argv) == 0
    assert set(_statuses(out).values()) == {"skipped"} and _mtimes(out) == before
    _save(_motion(seed=7), takes / "take1.npz")  # new content
    assert _batch(*argv) == 0
    assert _statuses(out) == {"take0.npz": "skipped", "take1.npz": "done", "take2.npz": "skipped"}
    after = _mtimes(out)
    assert [name for name in before if after[name] != before[name]] == ["take1.csv"]
    assert _batch(*argv, "--fps", "15") == 0  # an option changed: every output redone
    assert set(_statuses(out).values()) == {"done"}


def test_a_list_file_gives_its_paths_in_order_relative_to_its_folder_and_names_a_missing_line(tmp_path):
    takes = _takes(tmp_path / "takes")
    listing = tmp_path / "takes.txt"
    listing.write_text(f"# two takes\n\ntakes/take2.npz\n  {takes / 'take0.npz'}  \n")
    plan = plan_convert(listing, tmp_path / "out", {"to": "bvh"})
    assert [t.task_id for t in plan.tasks] == ["take2.npz", "take0.npz"]
    assert plan.tasks[0].output == str(tmp_path / "out" / "take2.bvh")
    listing.write_text("takes/take0.npz\ntakes/absent.npz\n")
    with pytest.raises(UsageError, match=r"takes.txt line 2: .*absent.npz does not exist"):
        plan_convert(listing, tmp_path / "out", {"to": "bvh"})


def test_outputs_that_would_overwrite_their_inputs_or_collide_are_refused_before_any_work(tmp_path):
    takes = _takes(tmp_path / "takes", count=1)
    assert _batch("convert", "--in", str(takes), "--out", str(takes), "--to", "npz") == 2  # --out is --in
    listing = tmp_path / "list.txt"
    listing.write_text("takes/take0.npz\n")
    assert _batch("convert", "--in", str(listing), "--out", str(takes), "--to", "npz") == 2  # over its input
    (takes / "take0.bvh").write_text("")  # take0.npz and take0.bvh would both write take0.npz
    assert _batch("convert", "--in", str(takes), "--out", str(tmp_path / "o"), "--to", "npz") == 2
    assert not (tmp_path / "o" / "batch_summary.json").exists()


# ---- the local engine --------------------------------------------------------------------------------------------
def dies_once_worker(task: Task) -> TaskResult:
    """A test worker: every task works for options["seconds"]; one with options["die"] then kills its
    worker process, on its first attempt only (a marker file remembers it) or on every one ("always")."""
    time.sleep(task.options["seconds"])
    marker = Path(task.options["marks"]) / f"{task.task_id}.died"
    if task.options.get("die") and (task.options.get("always") or not marker.exists()):
        marker.touch()
        os._exit(3)
    return TaskResult(task.task_id, "done", task.options["seconds"], None, task.output, None, 1)


def _sleepy_tasks(tmp_path: Path, die: str, **extra) -> list[Task]:
    """Tasks a-d; the ones before ``die`` work long enough to be running beside it when it dies."""
    return [Task(name, "convert", (), str(tmp_path / name),
                 {"marks": str(tmp_path), "seconds": 1.0 if name < die else 0.1, "die": name == die, **extra})
            for name in ("a", "b", "c", "d")]


def test_a_worker_killed_mid_task_is_retried_and_the_tasks_beside_it_are_unaffected(tmp_path):
    seen = []
    results = LocalEngine(workers=2).run(_sleepy_tasks(tmp_path, die="b"), worker=dies_once_worker, retries=1,
                                         on_result=seen.append)
    assert [(r.task_id, r.status, r.attempts) for r in results] == [
        ("a", "done", 1), ("b", "done", 2), ("c", "done", 1), ("d", "done", 1)]  # a ran beside b when it died
    assert sorted(r.task_id for r in seen) == ["a", "b", "c", "d"]


def test_a_task_whose_worker_always_dies_fails_after_its_retries_and_the_others_finish(tmp_path):
    results = LocalEngine(workers=2).run(_sleepy_tasks(tmp_path, die="c", always=True), worker=dies_once_worker,
                                         retries=1)
    assert [(r.task_id, r.status) for r in results] == [("a", "done"), ("b", "done"), ("c", "failed"), ("d", "done")]
    assert results[2].error == WORKER_DIED and results[2].attempts == 2


def test_engine_ray_without_ray_installed_exits_2_with_the_pip_hint(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # importlib.util.find_spec then says: not installed
    takes = _takes(tmp_path / "takes", count=1)
    assert _batch("convert", "--in", str(takes), "--out", str(tmp_path / "out"), "--to", "bvh", "--engine", "ray") == 2
    assert "pip install ray" in capsys.readouterr().err
    assert _batch("convert", "--in", str(takes), "--out", str(tmp_path / "out"), "--to", "bvh",
                  "--address", "10.0.0.5:6379") == 2  # an address is a Ray cluster's


# ---- fuse ------------------------------------------------------------------------------------------------------
def test_batch_fuse_gives_the_fused_motions_of_the_single_fuse_job(tmp_path):
    from jobs.demo import write_demo_capture

    captures = tmp_path / "captures"
    for seed in (1, 2):
        write_demo_capture(captures / f"capture{seed}", duration_s=12.0, seed=seed)
    out = tmp_path / "fused"
    assert _batch("fuse", "--in", str(captures), "--out", str(out), "--no-plots", "--workers", WORKERS) == 0
    for seed in (1, 2):
        folder = captures / f"capture{seed}"
        single = tmp_path / f"single{seed}"
        single.mkdir()
        assert cli.main(["fuse", "--imu", str(folder / "inertial.npz"), "--fits", str(folder / "kinect_fits.npz"),
                         "--chair", str(folder / "chair.ply"), "--chair-poses", str(folder / "chair_poses.npz"),
                         "--out", str(single / "fused.npz"), "--report", str(single / "r.json"), "--no-plots"]) == 0
        _assert_npz_equal(out / f"capture{seed}" / "fused.npz", single / "fused.npz")
        report = json.loads((out / f"capture{seed}" / "fuse_report.json").read_text())
        assert report["output"]["file"] == str(out / f"capture{seed}" / "fused.npz")


def test_a_capture_folder_without_fits_or_with_two_inertial_inputs_is_an_error_naming_the_names(tmp_path):
    folder = tmp_path / "capture"
    folder.mkdir()
    _save(_motion(1), folder / "inertial.npz")
    with pytest.raises(InputError, match=r"capture: no fits input \(looked for kinect_fits.npz or fits\)"):
        capture_files(folder)
    (folder / "kinect_fits.npz").write_bytes(b"")
    assert capture_files(folder)["chair"] is None
    (folder / "session.mcap").write_bytes(b"")
    with pytest.raises(InputError, match="holds both session.mcap and inertial.npz"):
        capture_files(folder)


def test_a_folder_input_hashes_to_one_digest_that_follows_its_files_contents_and_names(tmp_path):
    folder = tmp_path / "capture"
    (folder / "fits").mkdir(parents=True)
    (folder / "inertial.npz").write_bytes(b"imu")
    (folder / "fits" / "frame0.json").write_text("{}")
    task = Task("capture", "fuse", (str(folder),), str(tmp_path / "out"), {})

    def digest() -> str:
        (only,) = input_digests([task])["capture"].values()
        return only

    first = digest()
    os.utime(folder / "inertial.npz", ns=(1, 1))
    assert digest() == first  # a modification time is no change
    (folder / "fits" / "frame0.json").write_text("{ }")
    changed = digest()
    (folder / "fits" / "frame1.json").write_text("{}")
    assert len({first, changed, digest()}) == 3


# ---- dataset-build and synth-eval -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    from jobs.dataset import make_dataset

    root = tmp_path_factory.mktemp("batch-dataset") / "layout"
    make_dataset(root, 2, seed=1)  # one train, one test sequence (both_hands_0001)
    return root


def test_batch_dataset_build_writes_what_dataset_build_writes(dataset, tmp_path):
    reference, out = tmp_path / "reference", tmp_path / "batch"
    assert cli.main(["dataset", "build", "--from", f"motions:{dataset}", "--out", str(reference)]) == 0
    assert _batch("dataset-build", "--in", str(dataset), "--out", str(out), "--workers", "1") == 0
    names = sorted(p.name for p in reference.iterdir())
    assert names == sorted(p.name for p in out.iterdir() if not p.name.startswith("batch_"))
    for name in names:
        if name.endswith(".npz"):
            _assert_npz_equal(out / name, reference / name)
    assert json.loads((out / "manifest.json").read_text()) == json.loads((reference / "manifest.json").read_text())
    before = _mtimes(out)
    assert _batch("dataset-build", "--in", str(dataset), "--out", str(out)) == 0
    assert _summary(out)["gather"]["status"] == "skipped" and _mtimes(out) == before


def test_batch_synth_eval_pools_the_scores_eval_gives(dataset, tmp_path, capsys):
    results = tmp_path / "eval.json"
    assert cli.main(["eval", "--data", str(dataset), "--out", str(results), "--seconds", "1"]) == 0
    out = tmp_path / "batch"
    assert _batch("synth-eval", "--in", str(dataset), "--out", str(out), "--seconds", "1") == 0
    assert "| Table 3 |" in capsys.readouterr().out
    single, batch = json.loads(results.read_text()), json.loads((out / "results.json").read_text())
    assert batch["evaluated"] == single["evaluated"] == ["both_hands_0001"]
    numbers = ("scores", "summary")
    assert {k: v for k, v in batch.items() if k not in numbers} == {k: v for k, v in single.items() if k not in numbers}
    _assert_close(batch["scores"], single["scores"])
    _assert_close(batch["summary"], single["summary"])
