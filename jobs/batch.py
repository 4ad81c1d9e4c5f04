"""``batch JOB --in DIR|LIST.txt --out DIR``: one job on many sessions or sequences at once, one task
per input, on a process pool (``--engine local``, the default) or on Ray (``--engine ray``, an extra).

Why: a dataset like COUCH is hundreds of sequences; a lab re-cleans, re-exports and rebuilds them all
whenever the pipeline improves. Each task is one input through the same code as the single command,
so a batch's outputs are the single commands' outputs; the engines (jobs.batch_engine, jobs.batch_ray)
only spread the tasks.

Inputs (``--in``): a folder, whose entries the job takes are its inputs, sorted (hidden entries and
the --out folder left out); or a list file, one path per line (blank lines and lines starting with
"#" ignored, relative paths from the list's folder), in the list's order.

The jobs, what each reads and writes (OUT is --out):
- ``convert --to bvh|npz|csv``: every file of DIR that `convert` reads (.mcap, .mvnx, .bvh, .npz,
  .asset, MT Manager .txt/.csv); OUT/<input name without its extension>.<to>, written by
  jobs.convert.convert_file exactly as ``convert IN OUT`` writes it, with convert's options.
- ``fuse``: every sub-folder of DIR is one capture (CAPTURE_FILES): the inertial input, exactly one of
  session.mcap, inertial.npz, inertial.mvnx, inertial.bvh; the Kinect fits, kinect_fits.npz or a
  fits/ folder (BEHAVE layout); optional chair.ply (or chair.obj) and chair_poses.npz (or .json).
  jobs.demo.write_demo_capture writes such a folder. Writes OUT/<folder>/fused.npz and
  fuse_report.json with the plots beside it, as ``fuse`` writes them (jobs.fuse.run_fuse, which
  streams long sessions). A folder without an inertial input or fits, or with two of one, is a failed
  task whose error names the folder and the names looked for.
- ``dataset-build``: the sequence folders of a dataset folder (ingest.dataset_files) that its
  split.json names (a list: each folder's parent's split.json; ``--split-seed`` draws one instead);
  OUT/<name>.npz per sequence, the arrays ``dataset build`` writes for it; then, once, in this
  process, after every task: OUT/stats.npz (the train split's statistics) and OUT/manifest.json, as
  ``dataset build --from motions:DIR`` writes them. The split is at the seam the features have:
  jobs.dataset.build_dataset computes a sequence's features and adds them to the running statistics
  in one loop, so the per-sequence part (``sequence_feature_arrays``) writes the features and the
  gather step (``gather_features``) reads them back, one sequence at a time, for the statistics.
  Only the ``motions:`` source splits per sequence; couch:, motiondata: and cmu read a whole source.
- ``synth-eval``: the test split of a dataset folder (a list: the folders listed); OUT/<name>.json,
  the table-3 scores of every method on that sequence (synth.evaluation.evaluate on one sequence,
  the measures with their counts, or why the sequence is skipped); then, once, OUT/results.json (what
  ``eval`` writes as RESULTS.json, pooled over the sequences) and OUT/table3.md, printed. No PNG of
  rollouts: a task keeps no rollout.

Up to date, skipped: OUT/batch_manifest.json maps each output (relative to OUT) to what made it:
{"task", "job", "options", "tool_version", "inputs": {absolute path of each input: the sha256 of the
file, or for a folder of its listing, every file's path inside it with that file's sha256}, "files":
the files the task wrote, relative to OUT}. A task whose
entry (without "files") is what it would be now and whose files all exist is "skipped", not run. The
entries of the tasks about to run are dropped before they start, and each task's entry is written
when it is done, the manifest rewritten atomically each time: a batch that crashes loses only its
running tasks, and a re-run redoes only those and whatever input, option or version changed (the
content counts, not the modification time). The gather steps have entries too (keyed by their main
output, inputs the per-sequence outputs).

Every output file is written atomically (core.files.atomic_output, or the writers' own rename). A
fuse folder is written file by file: a task that fails half-way may leave a new fused.npz beside an
old report, with no manifest entry, so it is redone.

OUT/batch_summary.json: per task its status, seconds, peak RSS (MB), output, error and attempts;
totals; the engine, workers and wall time; the gather step. Progress on stderr: a tqdm bar with an
ETA on a terminal, else one line per task. Exit status 0 when every task is done or skipped (and the
gather step too), 1 when any failed.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import InputError, UsageError
from core.files import atomic_output, file_sha256, load_npz
from core.version import tool_version
from jobs.batch_engine import Engine, LocalEngine, Task, TaskResult, error_sentence, run_task

MANIFEST_FILE = "batch_manifest.json"
SUMMARY_FILE = "batch_summary.json"
MANIFEST_FORMAT = "couch-mocap batch manifest 1"
HASH_THREADS = 4  # sha256 releases the GIL on large buffers: a few threads read several inputs at once
CONVERT_TARGETS = ("bvh", "npz", "csv")
# The files of a capture folder for `batch fuse`, by role: the names each may have. A required role with
# none of them, or any role with two, makes the task fail.
CAPTURE_FILES = {
    "inertial": ("session.mcap", "inertial.npz", "inertial.mvnx", "inertial.bvh"),
    "fits": ("kinect_fits.npz", "fits"),
    "chair": ("chair.ply", "chair.obj"),
    "chair_poses": ("chair_poses.npz", "chair_poses.json"),
}
REQUIRED_CAPTURE_FILES = ("inertial", "fits")
FUSED_FILE, FUSE_REPORT_FILE = "fused.npz", "fuse_report.json"
FEATURES_STATS_FILE, FEATURES_MANIFEST_FILE = "stats.npz", "manifest.json"
EVAL_RESULTS_FILE, EVAL_TABLE_FILE = "results.json", "table3.md"


# ---- inputs ----------------------------------------------------------------------------------------------
def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies inside it (both resolved)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def read_list(path: Path) -> list[Path]:
    """The paths of a list file: one per line, blank lines and "#" lines ignored, relative ones from
    the list's folder; UsageError naming the line of one that does not exist."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise UsageError(f"--in {path}: not a readable list of paths ({error})") from None
    out = []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        entry = Path(text) if Path(text).is_absolute() else path.parent / text
        if not entry.exists():
            raise UsageError(f"{path} line {number}: {entry} does not exist")
        out.append(entry.absolute())
    return out


def refuse_out_over_in(source: Path, out: Path) -> None:
    """--out may lie inside the --in folder (it is left out of the inputs), not be it or hold it."""
    if _inside(source, out):
        raise UsageError(f"--out {out} is --in {source} or holds it: write the outputs to another folder")


def folder_entries(source: Path, out: Path, *, folders: bool, accepts: Callable[[Path], bool] | None = None) -> list[Path]:
    """The inputs a folder gives: its files (or sub-folders), sorted, hidden ones and --out left out."""
    return sorted(p.absolute() for p in source.iterdir()
                  if not p.name.startswith(".") and (p.is_dir() if folders else p.is_file())
                  and not _inside(p, out) and (accepts is None or accepts(p)))


def listed_inputs(source: Path, out: Path, *, folders: bool, accepts: Callable[[Path], bool] | None,
                  what: str) -> list[Path]:
    """--in as input paths: a folder's entries (``folder_entries``) or a list file's paths."""
    if source.is_dir():
        refuse_out_over_in(source, out)
        found = folder_entries(source, out, folders=folders, accepts=accepts)
    elif source.is_file():
        found = read_list(source)
    else:
        raise UsageError(f"--in {source}: no such folder or list file")
    if not found:
        raise UsageError(f"--in {source}: no inputs found (looked for {what})")
    return found


def input_files(path: Path) -> list[Path]:
    """An input's files: itself, or every file in it (a folder), sorted."""
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    return [path]


def _digest_files(paths: Sequence[Path]) -> dict[Path, str]:
    """sha256 of each file, a few at a time."""
    unique = sorted(set(paths))
    with ThreadPoolExecutor(max_workers=HASH_THREADS) as pool:
        return dict(zip(unique, pool.map(file_sha256, unique)))


def _folder_digest(folder: Path, digests: dict[Path, str]) -> str:
    """One sha256 for a folder: of its listing, every file's path inside it and sha256, sorted. One
    value per folder keeps the manifest small where a folder holds thousands of files (per-frame fits)."""
    listing = "".join(f"{p.relative_to(folder).as_posix()}\t{digests[p]}\n" for p in input_files(folder))
    return hashlib.sha256(listing.encode("utf-8")).hexdigest()


def input_digests(tasks: Sequence[Task]) -> dict[str, dict[str, str]]:
    """Per task id, {input path: sha256}: a file's own, a folder's of every file in it (``_folder_digest``)."""
    digests = _digest_files([p for task in tasks for name in task.inputs for p in input_files(Path(name))])
    return {task.task_id: {name: _folder_digest(Path(name), digests) if Path(name).is_dir() else digests[Path(name)]
                           for name in task.inputs} for task in tasks}


# ---- the manifest ----------------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    """``value`` as JSON gives it back (tuples as lists), so that stored and fresh entries compare equal."""
    return json.loads(json.dumps(value))


def written_files(output: Path, out: Path) -> list[str]:
    """The files a done task wrote, relative to OUT: its output file, or every file in its output folder."""
    return [p.relative_to(out).as_posix() for p in input_files(output) if p.is_file()]


@dataclass
class BatchManifest:
    """OUT/batch_manifest.json (module docstring): output (relative to OUT) -> what made it."""

    path: Path
    entries: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def load(cls, out: Path) -> BatchManifest:
        path = out / MANIFEST_FILE
        if not path.is_file():
            return cls(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if data.get("format") != MANIFEST_FORMAT or not isinstance(data.get("outputs"), dict):
                raise ValueError("not a batch manifest")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError) as error:
            raise InputError(f"{path}: not a readable {MANIFEST_FORMAT} ({error}); remove it to redo every task") \
                from None
        return cls(path, dict(data["outputs"]))

    def save(self) -> None:
        with atomic_output(self.path) as handle:
            json.dump({"format": MANIFEST_FORMAT, "outputs": self.entries}, handle, indent=1, sort_keys=True)
            handle.write("\n")

    def up_to_date(self, key: str, entry: dict, out: Path) -> bool:
        """Whether the stored entry for ``key`` is ``entry`` and every file it lists exists."""
        stored = self.entries.get(key)
        if not isinstance(stored, dict) or not stored.get("files"):
            return False
        made = {k: v for k, v in stored.items() if k != "files"}
        return made == entry and all((out / name).is_file() for name in stored["files"])

    def record(self, key: str, entry: dict, files: list[str]) -> None:
        self.entries[key] = {**entry, "files": files}
        self.save()

    def forget(self, keys: Sequence[str]) -> None:
        if any(key in self.entries for key in keys):
            for key in keys:
                self.entries.pop(key, None)
            self.save()


def manifest_key(output: str | Path, out: Path) -> str:
    return Path(output).relative_to(out).as_posix()


def manifest_entry(task: Task, digests: dict[str, str], version: str) -> dict:
    return _jsonable({"task": task.task_id, "job": task.job, "options": dict(task.options), "tool_version": version,
                      "inputs": digests})


# ---- plans: the tasks of each job, and their gather step ---------------------------------------------------
@dataclass(frozen=True)
class Gather:
    """The step that runs once in this process after every task: ``key`` its main output (relative to
    OUT, the manifest key), ``files`` what it writes, ``inputs`` what it reads (hashed: the tasks'
    outputs), ``options`` what else decides its content, ``write`` does it and returns a summary."""

    key: str
    files: tuple[str, ...]
    inputs: tuple[str, ...]
    options: dict
    write: Callable[[], dict]


@dataclass(frozen=True)
class Plan:
    """A batch's tasks and, for the jobs that have one, how to make its gather step."""

    tasks: tuple[Task, ...]
    gather: Callable[[], Gather] | None = None
    reserved: tuple[str, ...] = ()  # output names (relative to OUT) the gather step writes


def convert_suffixes() -> tuple[str, ...]:
    from ingest.motion_files import MOTIONDATA_SUFFIX, MTMANAGER_SUFFIXES

    return (".mcap", ".mvnx", ".bvh", ".npz", MOTIONDATA_SUFFIX, *MTMANAGER_SUFFIXES)


def plan_convert(source: Path, out: Path, options: dict) -> Plan:
    if options.get("to") not in CONVERT_TARGETS:
        raise UsageError(f"--to must be one of {', '.join(CONVERT_TARGETS)}, not {options.get('to')!r}")
    if options.get("fps") is not None and not options["fps"] > 0:
        raise UsageError(f"--fps must be positive, not {options['fps']}")
    suffixes = convert_suffixes()
    inputs = listed_inputs(source, out, folders=False, accepts=lambda p: p.suffix.lower() in suffixes,
                           what=f"files ending {', '.join(suffixes)}")
    return Plan(tuple(Task(p.name, "convert", (str(p),), str(out / f"{p.stem}.{options['to']}"), options)
                      for p in inputs))


def plan_fuse(source: Path, out: Path, options: dict) -> Plan:
    from jobs.fuse import fuse_options

    if not options["lag_s"] > 0:
        raise UsageError(f"--lag must be positive, not {options['lag_s']}")
    if options["min_confidence"] is not None and not 0.0 <= options["min_confidence"] <= 1.0:
        raise UsageError(f"--min-confidence must be between 0 and 1, not {options['min_confidence']}")
    fuse_options(weights=options["weights"])  # unknown weight names refused before any work
    folders = listed_inputs(source, out, folders=True, accepts=None, what="capture folders")
    return Plan(tuple(Task(f.name, "fuse", (str(f),), str(out / f.name), options) for f in folders))


def _sequence_folders(source: Path, out: Path, *, test_only: bool) -> tuple[list[Path], list[str], str]:
    """(sequence folders, the names of every sequence found, a description) of a dataset folder (its
    sequences, or its test split's) or a list of sequence folders."""
    from ingest.dataset_files import check_name, list_sequences, read_split

    if source.is_dir():
        refuse_out_over_in(source, out)
        names = [n for n in list_sequences(source) if not _inside(source / n, out)]
        chosen = read_split(source)["test"] if test_only else names
        return [(source / n).absolute() for n in chosen], names, str(source)
    if not source.is_file():
        raise UsageError(f"--in {source}: no such dataset folder or list file")
    folders = read_list(source)
    for folder in folders:
        if not folder.is_dir():
            raise UsageError(f"{source}: {folder} is not a sequence folder")
        check_name(folder.name)
    return folders, [f.name for f in folders], f"list {source}"


def plan_dataset_build(source: Path, out: Path, options: dict) -> Plan:
    from ingest.dataset_files import META_FILE, read_split
    from jobs.dataset import draw_split

    folders, names, described = _sequence_folders(source, out, test_only=False)
    if options["split_seed"] is not None:
        split = draw_split([f.name for f in folders], options["split_seed"])
    else:
        split = {"train": [], "test": []}
        for parent in dict.fromkeys(f.parent for f in folders):
            mine = {f.name for f in folders if f.parent == parent}
            own = read_split(parent)
            for part in ("train", "test"):
                split[part] += [n for n in own[part] if n in mine]
    in_split = set(split["train"]) | set(split["test"])
    folders = [f for f in folders if f.name in in_split]
    if not folders:
        raise UsageError(f"--in {source}: no sequence is in the split")
    unsplit = sorted(set(names) - in_split)
    tasks = tuple(Task(f.name, "dataset-build", (str(f),), str(out / f"{f.name}.npz"),
                       {"phases": options["phases"]}) for f in folders)

    def gather() -> Gather:
        files = [t.output for t in tasks] + [str(Path(t.inputs[0]) / META_FILE) for t in tasks]
        settings = {"split": split, "not_in_split": unsplit, "source": f"motions {described}",
                    "phases": options["phases"]}
        return Gather(FEATURES_MANIFEST_FILE, (FEATURES_STATS_FILE, FEATURES_MANIFEST_FILE), tuple(files), settings,
                      lambda: gather_features(out, tasks, **settings))

    return Plan(tasks, gather, (FEATURES_STATS_FILE, FEATURES_MANIFEST_FILE))


def plan_synth_eval(source: Path, out: Path, options: dict) -> Plan:
    from jobs.model import SHIPPED_MODEL

    seconds, seed = options["seconds"], options["seed"]
    if not np.isfinite(seconds) or seconds <= 0:
        raise UsageError(f"--seconds must be a positive number of seconds, not {seconds}")
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, not {seed}")
    ckpt = Path(options["ckpt"]) if options["ckpt"] is not None else SHIPPED_MODEL
    if not ckpt.is_file():
        raise UsageError(f"--ckpt {ckpt}: no such checkpoint" if options["ckpt"] is not None else
                         f"there is no shipped model at {ckpt}; pass --ckpt with a checkpoint of the three networks")
    folders, _, described = _sequence_folders(source, out, test_only=True)
    if not folders:
        raise UsageError(f"--in {source}: no sequence to evaluate (the test split is empty)")
    settings = {"ckpt": str(ckpt.absolute()), "seconds": float(seconds), "seed": int(seed)}
    tasks = tuple(Task(f.name, "synth-eval", (str(f), settings["ckpt"]), str(out / f"{f.name}.json"), settings)
                  for f in folders)

    def gather() -> Gather:
        context = {"data": described, "test_count": len(tasks), **settings}
        return Gather(EVAL_RESULTS_FILE, (EVAL_RESULTS_FILE, EVAL_TABLE_FILE), tuple(t.output for t in tasks),
                      context, lambda: gather_evaluation(out, tasks, **context))

    return Plan(tasks, gather, (EVAL_RESULTS_FILE, EVAL_TABLE_FILE))


PLANNERS: dict[str, Callable[[Path, Path, dict], Plan]] = {
    "convert": plan_convert, "fuse": plan_fuse, "dataset-build": plan_dataset_build, "synth-eval": plan_synth_eval}


def check_plan(plan: Plan, out: Path) -> None:
    """Refuse, before any work, outputs that two tasks share, that overwrite an input or lie inside
    one, or that take the name of a file the batch itself writes."""
    reserved = {MANIFEST_FILE, SUMMARY_FILE, *plan.reserved}
    owners: dict[str, str] = {}
    for task in plan.tasks:
        key = manifest_key(task.output, out)
        if key in reserved:
            raise UsageError(f"{task.task_id}: its output {key} is a file the batch writes itself; rename the input")
        if key in owners:
            raise UsageError(f"{owners[key]} and {task.task_id} would both write {Path(out) / key}")
        owners[key] = task.task_id
        for name in task.inputs:
            if _inside(Path(task.output), Path(name)) or _inside(Path(name), Path(task.output)):
                raise UsageError(f"{task.task_id}: its output {task.output} would overwrite its input {name}; "
                                 "choose another --out")


# ---- the tasks (run in the workers) ------------------------------------------------------------------------
def convert_task(task: Task) -> None:
    from jobs.convert import convert_file

    options = {k: v for k, v in task.options.items() if k != "to"}
    convert_file(Path(task.inputs[0]), Path(task.output), **options)


def capture_files(folder: Path) -> dict[str, Path | None]:
    """A capture folder's files by role (CAPTURE_FILES); InputError naming the folder for a required
    one missing or a role given twice."""
    if not folder.is_dir():
        raise InputError(f"{folder}: no such capture folder")
    found: dict[str, Path | None] = {}
    for role, names in CAPTURE_FILES.items():
        present = [folder / n for n in names if (folder / n).exists()]
        if len(present) > 1:
            raise InputError(f"{folder}: holds both {present[0].name} and {present[1].name} as its {role}: keep one")
        if not present and role in REQUIRED_CAPTURE_FILES:
            raise InputError(f"{folder}: no {role} input (looked for {' or '.join(names)})")
        found[role] = present[0] if present else None
    return found


def fuse_task(task: Task) -> None:
    from jobs.fuse import run_fuse

    files = capture_files(Path(task.inputs[0]))
    out = Path(task.output)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create {out}: {error.strerror or error}") from None
    run_fuse(files["inertial"], files["fits"], out / FUSED_FILE, out / FUSE_REPORT_FILE, chair=files["chair"],
             chair_poses=files["chair_poses"], progress=False, solver_workers=1, **task.options)


def _read_sequence(folder: Path):
    from ingest.dataset_files import read_sequence

    return read_sequence(folder.parent, folder.name)


def features_task(task: Task) -> None:
    from jobs.dataset import sequence_feature_arrays

    arrays = sequence_feature_arrays(_read_sequence(Path(task.inputs[0])), task.options["phases"])
    with atomic_output(task.output, "wb") as handle:
        np.savez(handle, **arrays)


def _measures(score) -> dict[str, list]:
    """A RolloutScore's four measures as [value or None, count], for the gather step to pool."""
    def pair(measure) -> list:
        return [float(measure.value) if np.isfinite(measure.value) else None, int(measure.count)]

    return {"foot_skating": pair(score.foot_skating), "penetration": pair(score.penetration),
            "penetration_with_hands": pair(score.penetration_with_hands),
            "distance_to_contact": pair(score.distance_to_contact)}


def eval_task(task: Task) -> None:
    from synth.evaluation import METHODS, evaluate, evaluation_sequence, skip_reason

    sequence = _read_sequence(Path(task.inputs[0]))
    options = task.options
    record = {"sequence": sequence.name, "interaction": sequence.interaction, "checkpoint": options["ckpt"],
              "seconds": options["seconds"], "seed": options["seed"], "skipped": skip_reason(sequence), "scores": []}
    if record["skipped"] is None:
        from jobs.synth import load_networks

        networks, _ = load_networks(Path(options["ckpt"]))
        evaluation = evaluate(networks, [evaluation_sequence(sequence)], METHODS, seconds=options["seconds"],
                              seed=options["seed"], keep_rollouts=0)
        record["scores"] = [{**s.to_dict(), "measures": _measures(s)} for s in evaluation.scores]
    with atomic_output(task.output) as handle:
        json.dump(record, handle, indent=1, allow_nan=False)
        handle.write("\n")


TASK_RUNNERS: dict[str, Callable[[Task], None]] = {
    "convert": convert_task, "fuse": fuse_task, "dataset-build": features_task, "synth-eval": eval_task}


# ---- the gather steps (run once, here) ---------------------------------------------------------------------
def _read_meta(folder: Path) -> dict:
    from ingest.dataset_files import META_FILE, check_meta

    path = folder / META_FILE
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not readable JSON ({error})") from None
    return check_meta(meta, str(path), InputError)


def gather_features(out: Path, tasks: Sequence[Task], *, split: dict, not_in_split: list[str], source: str,
                    phases: str, log=sys.stderr) -> dict:
    """OUT/stats.npz and OUT/manifest.json from the per-sequence features, read back one at a time, in
    the tasks' order (jobs.dataset.FeatureSummary, as `dataset build` makes them)."""
    from jobs.dataset import FeatureSummary

    summary = FeatureSummary(phases)
    train = set(split["train"])
    for task in tasks:
        a = load_npz(task.output, "sequence features npz")
        summary.add(task.task_id, Path(task.output).name, a, train=task.task_id in train,
                    interaction=str(a["interaction"]), meta=_read_meta(Path(task.inputs[0])))
    manifest = summary.write(out, source=source, split=split, not_in_split=not_in_split, log=log)
    return {"sequences": len(manifest["sequences"]), "train_frames": manifest["stats_train_frames"]}


def _nan(value) -> float:
    return float("nan") if value is None else float(value)


def rollout_score(row: dict):
    """A synth.evaluation.RolloutScore back from a per-sequence JSON row (its "measures" and to_dict)."""
    from synth.evaluation import Measure, RolloutScore

    m = {key: Measure(_nan(value), int(count)) for key, (value, count) in row["measures"].items()}
    per_hand = row["distance_per_hand_cm"]
    return RolloutScore(row["sequence"], row["method"], m["foot_skating"], m["penetration"],
                        m["penetration_with_hands"], m["distance_to_contact"],
                        (_nan(per_hand["right"]), _nan(per_hand["left"])), bool(row["reached_20cm"]),
                        int(row["approach_frames"]), int(row["frames"]))


def pooled_evaluation(records: Sequence[dict]):
    """The synth.evaluation.Evaluation that `eval` would have made from these per-sequence records
    (no rollouts): every score in the records' order, pooled per method."""
    from synth.evaluation import METHODS, RECORDED, Evaluation, summarise

    scores = tuple(rollout_score(row) for record in records for row in record["scores"])
    if not scores:
        raise InputError("none of the sequences can be evaluated: " +
                         "; ".join(r["skipped"] for r in records if r["skipped"]))
    names = [m.name for m in METHODS] + ([RECORDED] if any(s.method == RECORDED for s in scores) else [])
    first = records[0]
    return Evaluation(tuple(summarise(name, scores) for name in names), scores, (), float(first["seconds"]),
                      int(first["seed"]))


def gather_evaluation(out: Path, tasks: Sequence[Task], *, data: str, test_count: int, ckpt: str, seconds: float,
                      seed: int) -> dict:
    """OUT/results.json (`eval`'s RESULTS.json) and OUT/table3.md from the per-sequence records."""
    from jobs.eval import results, table_3

    records = []
    for task in tasks:
        try:
            records.append(json.loads(Path(task.output).read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"{task.output}: not readable JSON ({error})") from None
    evaluation = pooled_evaluation(records)
    skipped = [{"sequence": r["sequence"], "reason": r["skipped"]} for r in records if r["skipped"]]
    with atomic_output(out / EVAL_RESULTS_FILE) as handle:
        json.dump(results(evaluation, data=Path(data), ckpt=Path(ckpt), skipped=skipped, test_count=test_count),
                  handle, indent=2)
        handle.write("\n")
    with atomic_output(out / EVAL_TABLE_FILE) as handle:
        handle.write(f"Table 3 on {len(records) - len(skipped)} of the {test_count} sequences of {data} "
                     f"({seconds:g} s each, checkpoint {ckpt})\n\n{table_3(evaluation)}\n")
    return {"evaluated": len(records) - len(skipped), "skipped": len(skipped)}


# ---- progress ----------------------------------------------------------------------------------------------
class Progress:
    """A tqdm bar with an ETA on a terminal; elsewhere one plain line per task (with an ETA from the
    tasks run so far). Skipped tasks count as done at once and do not enter the rate."""

    def __init__(self, total: int, skipped: int, stream=None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.total, self.count, self.run_count, self.started = total, skipped, 0, time.perf_counter()
        self.bar = None
        if self.stream.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=skipped, unit="task", desc="batch", file=self.stream)
        elif skipped:
            print(f"{skipped} of {total} tasks up to date: skipped", file=self.stream, flush=True)

    def update(self, result: TaskResult) -> None:
        self.count += 1
        self.run_count += 1
        if self.bar is not None:
            self.bar.set_postfix_str(f"{result.task_id} {result.status}", refresh=False)
            self.bar.update(1)
            return
        left = self.total - self.count
        eta = (time.perf_counter() - self.started) / self.run_count * left
        error = f": {result.error}" if result.error else ""
        print(f"[{self.count}/{self.total}] {result.task_id} {result.status} in {result.seconds:.1f} s "
              f"(attempts {result.attempts}, ETA {eta:.0f} s){error}", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---- the batch ---------------------------------------------------------------------------------------------
def make_engine(name: str, *, address: str | None = None, workers: int | None = None) -> Engine:
    """--engine: "local" (LocalEngine) or "ray" (jobs.batch_ray.RayEngine; UsageError when ray is absent)."""
    if name == "local":
        if address is not None:
            raise UsageError("--address names a Ray cluster: it goes with --engine ray")
        return LocalEngine(workers)
    if name == "ray":
        from jobs.batch_ray import RayEngine, ray_available

        if not ray_available():
            raise UsageError("--engine ray needs the ray package, which is not installed: pip install ray "
                             "(or leave out --engine: the local process pool)")
        return RayEngine(address=address, workers=workers)
    raise UsageError(f"--engine must be local or ray, not {name!r}")


def _run_gather(plan: Plan, manifest: BatchManifest, out: Path, version: str, failed: int) -> dict:
    """The gather step, when the job has one: skipped when up to date, not run when a task failed."""
    if plan.gather is None:
        return {"status": "none"}
    if failed:
        return {"status": "not run", "error": f"{failed} task(s) failed: their outputs are missing"}
    gather = plan.gather()
    hashed = _digest_files([Path(name) for name in gather.inputs])
    digests = {name: hashed[Path(name)] for name in gather.inputs}
    entry = _jsonable({"task": "gather", "options": gather.options, "tool_version": version, "inputs": digests})
    files = [str(out / name) for name in gather.files]
    if manifest.up_to_date(gather.key, entry, out):
        return {"status": "skipped", "files": files}
    manifest.forget([gather.key])
    started = time.perf_counter()
    try:
        details = gather.write()
    except Exception as error:  # noqa: BLE001 - reported in the summary like a task's failure
        return {"status": "failed", "error": error_sentence(error), "files": []}
    manifest.record(gather.key, entry, list(gather.files))
    return {"status": "done", "seconds": round(time.perf_counter() - started, 3), "files": files, **details}


def run_batch(job: str, source: Path, out: Path, options: dict, *, engine: Engine, retries: int = 1,
              worker: Callable[[Task], TaskResult] = run_task, stream=None) -> dict:
    """Run ``job`` on every input of ``source`` into ``out`` (module docstring); returns the summary,
    also written to OUT/batch_summary.json."""
    if job not in PLANNERS:
        raise UsageError(f"batch jobs are {', '.join(PLANNERS)}, not {job!r}")
    wall = time.perf_counter()
    out = Path(out).absolute()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create {out}: {error.strerror or error}") from None
    plan = PLANNERS[job](Path(source), out, _jsonable(options))
    check_plan(plan, out)
    version = tool_version()
    digests = input_digests(plan.tasks)
    manifest = BatchManifest.load(out)
    entries = {t.task_id: manifest_entry(t, digests[t.task_id], version) for t in plan.tasks}
    keys = {t.task_id: manifest_key(t.output, out) for t in plan.tasks}
    results: dict[str, TaskResult] = {}
    for task in plan.tasks:
        if manifest.up_to_date(keys[task.task_id], entries[task.task_id], out):
            results[task.task_id] = TaskResult(task.task_id, "skipped", 0.0, None, task.output, None, 0)
    to_run = [t for t in plan.tasks if t.task_id not in results]
    manifest.forget([keys[t.task_id] for t in to_run])
    progress = Progress(len(plan.tasks), len(results), stream)
    by_id = {t.task_id: t for t in plan.tasks}

    def on_result(result: TaskResult) -> None:
        if result.status == "done":
            task = by_id[result.task_id]
            manifest.record(keys[task.task_id], entries[task.task_id], written_files(Path(task.output), out))
        progress.update(result)

    try:
        if to_run:
            for result in engine.run(to_run, worker=worker, retries=retries, on_result=on_result):
                results[result.task_id] = result
    finally:
        progress.close()
    ordered = [results[t.task_id] for t in plan.tasks]
    failed = sum(r.status == "failed" for r in ordered)
    gather = _run_gather(plan, manifest, out, version, failed)
    counts = {status: sum(r.status == status for r in ordered) for status in ("done", "skipped", "failed")}
    wall_s = time.perf_counter() - wall
    summary = {"job": job, "in": str(source), "out": str(out), "engine": engine.name,
               "workers": getattr(engine, "workers", None), "retries": retries, "tool_version": version,
               "wall_s": round(wall_s, 3),
               "totals": {"tasks": len(ordered), **counts,
                          "task_seconds": round(sum(r.seconds for r in ordered), 3),
                          "tasks_per_minute": round(counts["done"] * 60 / wall_s, 2) if counts["done"] else None},
               "gather": gather, "tasks": [asdict(r) for r in ordered]}
    with atomic_output(out / SUMMARY_FILE) as handle:
        json.dump(summary, handle, indent=2)
        handle.write("\n")
    return summary


def succeeded(summary: dict) -> bool:
    """Every task done or skipped, and the gather step (where there is one) too."""
    return summary["totals"]["failed"] == 0 and summary["gather"]["status"] in ("none", "done", "skipped")


# ---- the command -------------------------------------------------------------------------------------------
def job_options(args) -> dict:
    """The JOB options of ``batch JOB`` as the task options (the single job's function's keywords)."""
    if args.batch_job == "convert":
        return {"to": args.to, "rig": args.rig, "skeleton": args.skeleton, "fps": args.fps, "joint_map": args.map,
                "euler_order": args.euler_order, "unit": args.unit, "up": args.up, "height": args.height,
                "first_frame": args.first_frame, "as_": args.as_, "device_id": args.device_id,
                "character": args.character}
    if args.batch_job == "fuse":
        from jobs.common import key_floats

        return {"online": args.online, "offset_s": args.offset, "skeleton": args.skeleton, "fps": args.fps,
                "lag_s": args.lag, "plots": not args.no_plots, "yaw_only": not args.full_rotation,
                "weights": key_floats(args.weight, "--weight"), "min_confidence": args.min_confidence,
                "feet_placed_by_fits": args.feet_placed_by_fits}
    if args.batch_job == "dataset-build":
        return {"phases": args.phases, "split_seed": args.split_seed}
    from synth.evaluation import DEFAULT_SECONDS

    return {"ckpt": None if args.ckpt is None else str(args.ckpt),
            "seconds": DEFAULT_SECONDS if args.seconds is None else args.seconds, "seed": args.seed}


def run(args) -> int:
    if args.retries < 0:
        raise UsageError(f"--retries must be 0 or more, not {args.retries}")
    engine = make_engine(args.engine, address=args.address, workers=args.workers)
    summary = run_batch(args.batch_job, args.in_, args.out, job_options(args), engine=engine, retries=args.retries)
    table = Path(summary["out"]) / EVAL_TABLE_FILE
    if args.batch_job == "synth-eval" and summary["gather"]["status"] in ("done", "skipped"):
        print(table.read_text(encoding="utf-8"))
    failures = [f"{r['task_id']}: {r['error']}" for r in summary["tasks"] if r["status"] == "failed"]
    print(json.dumps({"out": summary["out"], "summary": str(Path(summary["out"]) / SUMMARY_FILE),
                      "totals": summary["totals"], "gather": summary["gather"]["status"],
                      "wall_s": summary["wall_s"]}))
    for line in failures:
        print(f"failed {line}", file=sys.stderr)
    if summary["gather"].get("error"):
        print(f"gather step: {summary['gather']['error']}", file=sys.stderr)
    return 0 if succeeded(summary) else 1

