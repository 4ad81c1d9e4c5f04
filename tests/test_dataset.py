"""The dataset layout (ingest.dataset_files) and the `dataset build` / `dataset inspect` jobs."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import cli
from body.motion import load_motion
from core.errors import InputError, UsageError
from fusion.align import RigidTransform
from ingest.dataset_files import (
    DatasetSequence,
    list_sequences,
    read_sequence,
    read_split,
    write_sequence,
    write_split,
)
from jobs.dataset import STD_FLOOR, seated_frames, transform_motion
from sim.capture import Chair, sitting_motion
from sim.chairs import ChairParameters, chair_mesh
from synth.chair import box_mesh, merge_meshes
from synth.layout import couch_layouts


def _scene_to_chair(chair: Chair) -> RigidTransform:
    c, s = math.cos(math.radians(chair.yaw_deg)), math.sin(math.radians(chair.yaw_deg))
    return RigidTransform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), chair.translation).inverse()


def _sequence(name: str, seed: int, interaction: str = "right_hand", box: bool = False) -> DatasetSequence:
    """A short procedural sitting take in its chair's frame, with a right-hand contact run."""
    chair = Chair()
    motion = transform_motion(sitting_motion(6.0, 30.0, seed=seed), _scene_to_chair(chair))
    t = motion.frame_count
    contacts = np.zeros((t, 2), bool)
    targets = np.full((t, 2, 3), np.nan)
    contacts[60:90, 0] = True
    targets[40:90, 0] = [0.2, -0.22, chair.seat_height_m]
    if box:
        d, w, h = chair.seat_depth_m, chair.seat_width_m, chair.seat_height_m
        vertices, triangles = merge_meshes([box_mesh((-d / 2, -w / 2, 0.0), (d / 2, w / 2, h)),
                                            box_mesh((-d / 2 - 0.05, -w / 2, h + 1e-4), (-d / 2, w / 2, h + 0.45))])
    else:
        vertices, triangles = chair_mesh(ChairParameters(seat_height_m=chair.seat_height_m))
    return DatasetSequence(name, motion, contacts, targets, vertices, triangles,
                           {"interaction": interaction, "seed": seed, "chair": "test"})


@pytest.fixture(scope="module")
def layout_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout")
    seqs = [_sequence("sit_a", 1), _sequence("sit_b", 2, "both_hands", box=True), _sequence("sit_c", 3, "no_contact")]
    for s in seqs:
        write_sequence(root, s)
    write_split(root, ["sit_a", "sit_b"], ["sit_c"])
    return root, seqs


def test_a_layout_folder_reads_back_exactly_what_was_written(layout_dir):
    root, seqs = layout_dir
    assert list_sequences(root) == ["sit_a", "sit_b", "sit_c"]
    assert read_split(root) == {"train": ["sit_a", "sit_b"], "test": ["sit_c"]}
    for s in seqs:
        back = read_sequence(root, s.name)
        for key, value in s.motion.to_arrays().items():
            np.testing.assert_array_equal(back.motion.to_arrays()[key], value, err_msg=key)
        np.testing.assert_array_equal(back.hand_contacts, s.hand_contacts)
        np.testing.assert_array_equal(back.hand_targets, s.hand_targets)  # NaN where NaN
        np.testing.assert_array_equal(back.chair_vertices, s.chair_vertices)
        np.testing.assert_array_equal(back.chair_triangles, s.chair_triangles)
        assert back.meta == s.meta
    assert not list(root.glob("**/.*partial*"))  # atomic writes leave no temporaries


def _copy(root, tmp_path):
    import shutil

    target = tmp_path / "copy"
    shutil.copytree(root, target)
    return target


@pytest.mark.parametrize("part", ["motion.npz", "chair.ply", "meta.json"])
def test_a_missing_part_is_refused_naming_the_file(layout_dir, tmp_path, part):
    root = _copy(layout_dir[0], tmp_path)
    (root / "sit_a" / part).unlink()
    with pytest.raises(InputError, match=f"sit_a/{part}"):
        read_sequence(root, "sit_a")


@pytest.mark.parametrize("part", ["motion.npz", "chair.ply", "meta.json"])
def test_a_corrupt_part_is_refused_naming_the_file(layout_dir, tmp_path, part):
    root = _copy(layout_dir[0], tmp_path)
    path = root / "sit_a" / part
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(InputError, match=f"sit_a/{part}"):
        read_sequence(root, "sit_a")


def _rewrite_extras(root, name, **arrays):
    path = root / name / "motion.npz"
    with np.load(path) as npz:
        content = {k: npz[k] for k in npz.files}
    content.update(arrays)
    np.savez(path, **content)
    return path


def test_extra_arrays_of_the_wrong_shape_or_a_contact_without_target_are_refused(layout_dir, tmp_path):
    root = _copy(layout_dir[0], tmp_path)
    s = layout_dir[1][0]
    _rewrite_extras(root, "sit_a", hand_contacts=s.hand_contacts[:, :1])
    with pytest.raises(InputError, match="motion.npz: hand_contacts must be"):
        read_sequence(root, "sit_a")
    targets = s.hand_targets.copy()
    targets[70, 0] = np.nan  # in contact at frame 70, no target
    _rewrite_extras(root, "sit_a", hand_contacts=s.hand_contacts, hand_targets=targets)
    with pytest.raises(InputError, match="right hand is in contact at frame 70 but has no target"):
        read_sequence(root, "sit_a")
    with np.load(root / "sit_a" / "motion.npz") as npz:
        content = {k: npz[k] for k in npz.files if k != "hand_targets"}
    np.savez(root / "sit_a" / "motion.npz", **content)
    with pytest.raises(InputError, match="missing keys hand_targets"):
        read_sequence(root, "sit_a")


def test_a_split_naming_an_absent_sequence_or_both_sides_is_refused(layout_dir, tmp_path):
    root = _copy(layout_dir[0], tmp_path)
    (root / "split.json").write_text(json.dumps({"train": ["sit_a", "nope"], "test": []}))
    with pytest.raises(InputError, match="split.json: names nope"):
        read_split(root)
    (root / "split.json").write_text(json.dumps({"train": ["sit_a"], "test": ["sit_a"]}))
    with pytest.raises(InputError, match="in both train and test"):
        read_split(root)
    with pytest.raises(UsageError, match="in both"):
        write_split(root, ["sit_a"], ["sit_a"])


def test_a_motion_not_at_30_fps_is_refused_when_written():
    s = _sequence("x", 4)
    with pytest.raises(UsageError, match="30 fps"):
        DatasetSequence("x", s.motion.resample(60.0), s.hand_contacts, s.hand_targets, s.chair_vertices,
                        s.chair_triangles, s.meta)


@pytest.fixture(scope="module")
def built(layout_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("features")
    code = cli.main(["dataset", "build", "--from", f"motions:{layout_dir[0]}", "--out", str(out)])
    assert code == 0
    return out


def test_build_writes_each_sequence_with_the_layout_sizes_and_a_manifest(built, layout_dir):
    layouts = couch_layouts()
    manifest = json.loads((built / "manifest.json").read_text())
    assert manifest["layout_version"] == layouts.version
    assert manifest["layout_fingerprint"] == layouts.fingerprint()
    assert [r["name"] for r in manifest["sequences"]] == ["sit_a", "sit_b", "sit_c"]
    assert manifest["split"] == {"train": ["sit_a", "sit_b"], "test": ["sit_c"]}
    for r, s in zip(manifest["sequences"], layout_dir[1]):
        a = np.load(built / f"{r['name']}.npz")
        assert r["frames"] == s.motion.frame_count
        for block in layouts.posenet_input.names:
            assert a[block].shape == (s.motion.frame_count, layouts.posenet_input.size(block))
            assert a[block].dtype == np.float32
        assert a["controlnet"].shape == (s.motion.frame_count, layouts.controlnet_input.total)
        assert a["labels"].shape == (s.motion.frame_count, 5)
        np.testing.assert_array_equal(a["labels"][:, 1], s.hand_contacts[:, 0])  # the given right-hand contacts


def test_stats_come_from_the_train_split_only_with_zero_std_set_to_one(built):
    layouts = couch_layouts()
    names = layouts.posenet_input.names
    train = [np.load(built / f"{n}.npz") for n in ("sit_a", "sit_b")]
    pose = np.concatenate([np.concatenate([a[b] for b in names], axis=1)[a["valid"]] for a in train]).astype(np.float64)
    control = np.concatenate([a["controlnet"][a["valid"]] for a in train]).astype(np.float64)
    stats = np.load(built / "stats.npz")
    for key, x in (("posenet_input", pose), ("controlnet_input", control)):
        std = x.std(axis=0)
        np.testing.assert_allclose(stats[f"{key}_mean"], x.mean(axis=0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(stats[f"{key}_std"], np.where(std < STD_FLOOR, 1.0, std), rtol=1e-4, atol=1e-6)
    constant = pose.std(axis=0) == 0
    assert constant.any() and np.all(stats["posenet_input_std"][constant] == 1.0)
    test = np.load(built / "sit_c.npz")
    all_mean = np.concatenate([pose, np.concatenate([test[b] for b in names], axis=1)]).mean(axis=0)
    assert not np.allclose(stats["posenet_input_mean"], all_mean, atol=1e-6)  # the test split left out


def test_a_bad_source_is_one_sentence_and_exit_2(tmp_path, capsys):
    assert cli.main(["dataset", "build", "--from", "somewhere", "--out", str(tmp_path)]) == 2
    assert "--from must be motions:DIR, couch:DIR, motiondata:DIR or cmu" in capsys.readouterr().err
    assert cli.main(["dataset", "build", "--from", f"motions:{tmp_path / 'none'}", "--out", str(tmp_path)]) == 2
    assert "no such dataset folder" in capsys.readouterr().err


def test_missing_cmu_clips_are_a_usage_error_saying_so(tmp_path):
    from jobs.dataset import cmu_sequences

    with pytest.raises(UsageError, match="the CMU clips are not found"):
        cmu_sequences(tmp_path)


@pytest.mark.parametrize("which", ["built", "layout"])
def test_inspect_counts_interactions_and_writes_a_png(which, built, layout_dir, tmp_path, capsys):
    root = built if which == "built" else layout_dir[0]
    png = tmp_path / "look.png"
    assert cli.main(["dataset", "inspect", str(root), "--png", str(png)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert summary["png"] == str(png) and summary["sequences"] == 3
    assert summary["interactions"]["right_hand"]["sequences"] == 1
    assert summary["interactions"]["both_hands"]["sequences"] == 1
    assert summary["sizes"]["I"] == 2048 and summary["sizes"]["E"] == 2034


def test_cmu_build_puts_the_stool_under_the_seated_pelvis(real_data, tmp_path):
    out = tmp_path / "cmu"
    assert cli.main(["dataset", "build", "--from", "cmu", "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert {r["name"]: r["interaction"] for r in manifest["sequences"]} == {"cmu_14_27": "no_contact",
                                                                           "cmu_07_01": "locomotion"}
    a = np.load(out / "cmu_14_27.npz")
    seat_top = a["chair_vertices"][:, 2].max()
    joints = a["joints"].astype(np.float64)
    seated = seated_frames(load_motion_like(joints, a["time"]))
    assert seated.sum() > 150
    above = joints[seated, 0, 2] - seat_top
    assert above.min() > 0.05 and above.max() < 0.15
    # over the seat: the pelvis within the stool's footprint (0.40 m square) while seated
    assert np.all(np.abs(joints[seated, 0, :2]) < 0.2)
    assert a["labels"][:, 0].sum() > 150  # the pelvis label sees the seat
    assert not a["hand_contacts"].any() and np.isnan(a["hand_targets"]).all()
    assert a["I"].shape == (len(a["time"]), 2048) and np.isfinite(a["I"]).all()
    walk = np.load(out / "cmu_07_01.npz")
    assert walk["labels"][:, 0].sum() == 0
    assert np.linalg.norm(walk["joints"][:, 0, :2], axis=1).min() > 0.6  # the stool stands off the path


def load_motion_like(joints, time):
    """A minimal Motion carrying the joints (seated_frames reads only joints and time)."""
    from body.motion import Motion

    t = len(time)
    return Motion(poses=np.zeros((t, 72)), trans=joints[:, 0], joints=joints, time=time)


def test_load_motion_reads_a_sequence_motion_as_a_plain_motion(layout_dir):
    motion = load_motion(layout_dir[0] / "sit_a" / "motion.npz")
    assert motion.frame_count == layout_dir[1][0].motion.frame_count


def test_several_sources_build_one_folder_each_keeping_its_split_and_repeated_names_are_refused(
        layout_dir, tmp_path, capsys):
    made = tmp_path / "made"
    assert cli.main(["dataset", "make", "--out", str(made), "--sequences", "2", "--seed", "4"]) == 0
    from ingest.dataset_files import read_split

    made_split = read_split(made)
    out = tmp_path / "both"
    assert cli.main(["dataset", "build", "--from", f"motions:{layout_dir[0]}", "--from", f"motions:{made}",
                     "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    names = [r["name"] for r in manifest["sequences"]]
    assert names[:3] == ["sit_a", "sit_b", "sit_c"] and len(names) == 5
    assert manifest["split"] == {"train": ["sit_a", "sit_b", *made_split["train"]],
                                 "test": ["sit_c", *made_split["test"]]}
    assert str(layout_dir[0]) in manifest["source"] and str(made) in manifest["source"]
    stats = np.load(out / "stats.npz")
    one = np.load(tmp_path / "one" / "stats.npz") if cli.main(
        ["dataset", "build", "--from", f"motions:{layout_dir[0]}", "--out", str(tmp_path / "one")]) == 0 else None
    assert int(stats["train_frames"]) > int(one["train_frames"])  # the joint train split's statistics
    capsys.readouterr()
    assert cli.main(["dataset", "build", "--from", f"motions:{layout_dir[0]}", "--from", f"motions:{layout_dir[0]}",
                     "--out", str(tmp_path / "twice")]) == 2
    assert "sequence 'sit_a' comes from both" in capsys.readouterr().err


def test_split_seed_draws_a_reproducible_split_instead_of_the_folders(layout_dir, tmp_path):
    from jobs.dataset import draw_split

    assert draw_split(["a", "b", "c", "d", "e"], 7) == draw_split(["e", "d", "c", "b", "a"], 7)
    out = tmp_path / "seeded"
    assert cli.main(["dataset", "build", "--from", f"motions:{layout_dir[0]}", "--out", str(out),
                     "--split-seed", "5"]) == 0
    split = json.loads((out / "manifest.json").read_text())["split"]
    assert split == draw_split(["sit_a", "sit_b", "sit_c"], 5) and len(split["test"]) == 1


def test_dataset_make_writes_every_interaction_type_into_the_layout_with_a_split(tmp_path):
    import cli
    from ingest.dataset_files import INTERACTION_TYPES, list_sequences, read_sequence, read_split

    out = tmp_path / "made"
    assert cli.main(["dataset", "make", "--out", str(out), "--sequences", "6", "--seed", "4"]) == 0
    names = list_sequences(out)
    assert len(names) == 6
    kinds = {read_sequence(out, n).interaction for n in names}
    assert kinds == set(INTERACTION_TYPES)  # each of table 1's types once when N >= 6
    split = read_split(out)
    assert sorted(split["train"] + split["test"]) == sorted(names) and split["test"]
    touching = [read_sequence(out, n) for n in names if read_sequence(out, n).interaction == "both_hands"][0]
    assert touching.hand_contacts.any(axis=0).all()  # both hands touch the chair
    assert cli.main(["dataset", "make", "--out", str(tmp_path / "none"), "--sequences", "0"]) == 2


def test_dataset_make_prefix_names_every_sequence_and_keeps_the_seeds_split(tmp_path, capsys):
    from ingest.dataset_files import list_sequences, read_split

    plain, prefixed = tmp_path / "plain", tmp_path / "prefixed"
    assert cli.main(["dataset", "make", "--out", str(plain), "--sequences", "2", "--seed", "4"]) == 0
    assert cli.main(["dataset", "make", "--out", str(prefixed), "--sequences", "2", "--seed", "4",
                     "--prefix", "s4_"]) == 0
    assert list_sequences(prefixed) == [f"s4_{n}" for n in list_sequences(plain)]
    assert read_split(prefixed) == {k: [f"s4_{n}" for n in v] for k, v in read_split(plain).items()}
    capsys.readouterr()
    assert cli.main(["dataset", "make", "--out", str(tmp_path / "bad"), "--sequences", "2", "--prefix", "a/b"]) == 2
    assert "must be letters, digits" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_dataset_make_chairs_draws_only_the_given_kinds_and_refuses_unknown_ones(tmp_path, capsys):
    import json as _json

    from ingest.dataset_files import list_sequences, read_sequence

    out = tmp_path / "arm"
    assert cli.main(["dataset", "make", "--out", str(out), "--sequences", "3", "--seed", "2", "--chairs", "armchair"]) == 0
    assert _json.loads(capsys.readouterr().out)["by_chair"] == {"armchair": 3}
    assert all(read_sequence(out, n).meta["chair"]["armrests"] for n in list_sequences(out))
    code = cli.main(["dataset", "make", "--out", str(tmp_path / "bad"), "--sequences", "2", "--chairs", "stool,sofa"])
    assert code == 2 and "sofa" in capsys.readouterr().err and not (tmp_path / "bad").exists()
