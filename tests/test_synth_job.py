"""`cli.py synth` (jobs/synth.py): files in, a synthesized Motion out, with tiny "hold" networks
(tests/test_synthesis.py: a PoseNet that predicts the pose staying put) saved as a checkpoint."""
from __future__ import annotations

import json

import numpy as np
import pytest

import cli
from body.motion import load_motion
from fusion.align import RigidTransform, yaw_matrix
from ingest.bvh import read_bvh
from ingest.chairs import save_chair_triangles
from synth.chair import ChairMesh
from synth.checkpoint import save_checkpoint
from synth.labels import LABELS
from synth.synthesis import FREE, ContactGoal, standing_take
from synth.training import small_config
from tests.test_features import SKELETON, box_chair
from tests.test_synthesis import SEAT_TOP, hold_networks, hold_output

POSE = RigidTransform(yaw_matrix(np.radians(90.0)), np.array([2.0, 1.0, 0.0]))  # the chair's place in the scene


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """(chair mesh file in the chair frame, hold checkpoint, pose file putting the chair at POSE)."""
    root = tmp_path_factory.mktemp("synth")
    placed = box_chair()
    chair = ChairMesh(placed.vertices, placed.triangles)
    mesh = root / "chair.ply"
    save_chair_triangles(chair.vertices, chair.triangles, mesh)
    nets = hold_networks(hold_output(chair, standing_take(chair, SKELETON)), noise=1e-6)
    ckpt = save_checkpoint(root / "hold.safetensors", nets, config=small_config("starke"))
    pose = root / "pose.json"
    pose.write_text(json.dumps([{"time": 0.0, "rotation": POSE.rotation.tolist(),
                                 "translation": POSE.translation.tolist()}]))
    return mesh, ckpt, pose


def _run(capsys, mesh, ckpt, out, *extra):
    code = cli.main(["synth", "--chair", str(mesh), "--chair-frame", "mesh", "--ckpt", str(ckpt), "--out", str(out),
                     "--seconds", "0.4", *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_synth_writes_a_30_fps_synthesized_motion_with_its_contact_labels_and_a_bvh(files, tmp_path, capsys):
    mesh, ckpt, _ = files
    out, bvh = tmp_path / "sit.npz", tmp_path / "sit.bvh"
    code, stdout, _ = _run(capsys, mesh, ckpt, out, "--contacts", f"right_hand=0,0,{SEAT_TOP}", "--bvh", str(bvh))
    assert code == 0
    report = json.loads(stdout)
    motion = load_motion(out)
    assert motion.frame_count == 12 == report["frames"] and motion.mocap_framerate == 30.0
    assert motion.provenance_names == ("synthesized",)
    with np.load(out) as npz:
        assert npz["contact_labels"].shape == (12, len(LABELS)) and list(npz["contact_label_names"]) == list(LABELS)
        assert npz["hand_targets"].shape == (12, 2, 3)
    assert read_bvh(bvh).frame_count == 12
    right, = report["contacts"]  # the left hand, left out, has no contact
    assert right["hand"] == "right" and right["kept"] and right["source"] == "given"
    assert report["checkpoint"] == str(ckpt) and report["chair"]["chair_frame"] == "mesh"


def test_synth_contacts_are_in_the_scene_frame_of_the_posed_chair(files, tmp_path, capsys):
    mesh, ckpt, pose = files
    on_seat = np.array([0.05, -0.1, SEAT_TOP])  # chair frame
    scene = POSE.apply(on_seat)
    code, stdout, _ = _run(capsys, mesh, ckpt, tmp_path / "posed.npz", "--chair-pose", str(pose),
                           "--contacts", "right_hand=" + ",".join(f"{v:.6f}" for v in scene))
    assert code == 0
    report = json.loads(stdout)
    np.testing.assert_allclose(report["contacts"][0]["point"], on_seat, atol=1e-5)
    motion = load_motion(tmp_path / "posed.npz")
    # the standing start faces the chair 2 m in front of it: in the scene, near the posed chair
    assert np.linalg.norm(motion.joints[0, 0, :2] - POSE.translation[:2]) == pytest.approx(2.0, abs=0.3)


def test_synth_refuses_far_contacts_bad_specs_and_a_moving_chair_and_writes_nothing(files, tmp_path, capsys):
    mesh, ckpt, _ = files
    out = tmp_path / "none.npz"
    code, _, err = _run(capsys, mesh, ckpt, out, "--contacts", f"right_hand=0,0,{SEAT_TOP + 0.3}")
    assert code == 2 and "cm" in err and not out.exists()
    code, _, err = _run(capsys, mesh, ckpt, out, "--contacts", "right_hand=1,2")
    assert code == 2 and "three finite numbers" in err
    code, _, err = _run(capsys, mesh, ckpt, out, "--contacts", "nose=1,2,3")
    assert code == 2 and "right_hand=x,y,z" in err
    moving = tmp_path / "moving.json"
    moving.write_text(json.dumps([{"time": 0.0, "rotation": np.eye(3).tolist(), "translation": [0, 0, 0]},
                                  {"time": 1.0, "rotation": np.eye(3).tolist(), "translation": [0.05, 0, 0]}]))
    code, _, err = _run(capsys, mesh, ckpt, out, "--chair-pose", str(moving))
    assert code == 2 and "the chair moves" in err and not out.exists()


def test_contact_specs_give_points_sampled_hands_and_free_hands():
    from jobs.synth import contact_goals

    chair = ChairMesh(box_chair().vertices, box_chair().triangles, POSE)
    goal, = contact_goals(["left_hand=sample"], chair)
    assert goal == ContactGoal(FREE, None)
    goal, = contact_goals(["right_hand=" + ",".join(map(str, POSE.apply(np.array([0.1, 0.0, 0.4]))))], chair)
    np.testing.assert_allclose(goal.right, [0.1, 0.0, 0.4], atol=1e-9)
    assert goal.left == FREE
    assert contact_goals(None, chair) == (ContactGoal(None, None),)


# ---- extend --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recording():
    """A 60 fps recording of the standing start (the hold networks' pose), SMPL layout."""
    from dataclasses import replace as _replace

    placed = box_chair()
    take = standing_take(ChairMesh(placed.vertices, placed.triangles), SKELETON).resample(60.0)
    return _replace(take, time=take.time + 3.0)  # its own clock, not starting at 0


def test_extend_keeps_every_recorded_frame_bit_for_bit_and_continues_at_its_rate(files, recording, tmp_path, capsys):
    from body.motion import save_motion

    mesh, ckpt, _ = files
    source, out = tmp_path / "take.npz", tmp_path / "extended.npz"
    save_motion(recording, source)
    code = cli.main(["extend", str(source), "--chair", str(mesh), "--chair-frame", "mesh", "--ckpt", str(ckpt),
                     "--contacts", f"right_hand=0,0,{SEAT_TOP}", "--seconds", "0.5", "--out", str(out), "--no-ik"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0
    extended = load_motion(out)
    n = recording.frame_count
    for name, value in recording.to_arrays().items():
        if np.ndim(value) and name not in ("provenance_names",):
            np.testing.assert_array_equal(getattr(extended, name)[:n] if name not in ("betas",) else extended.betas,
                                          value, err_msg=name)
    new = extended.frame_count - n
    assert new == report["synthesized_frames"] == 30  # 0.5 s at the recording's 60 fps
    np.testing.assert_allclose(np.diff(extended.time), 1 / 60, atol=1e-9)
    assert extended.mocap_framerate == 60.0
    names = extended.provenance_names
    assert [names[c] for c in extended.provenance[n:]] == ["synthesized"] * new
    assert [names[c] for c in extended.provenance[:n]] == [recording.provenance_names[c] for c in recording.provenance]
    # the hold networks keep the pose: the first new frame continues the last recorded one
    assert np.abs(extended.joints[n] - extended.joints[n - 1]).max() < 0.01
    with np.load(out) as npz:
        np.testing.assert_array_equal(npz["synthesized_frames"], np.arange(n, n + new))
        assert npz["contact_labels"].shape == (new, len(LABELS))


def test_extend_at_30_fps_appends_the_synthesized_frames_as_they_are(recording):
    from jobs.extend import extend_motion
    from synth.synthesis import SynthesisRequest, synthesize

    take = recording.resample(30.0)
    placed = box_chair()
    chair = ChairMesh(placed.vertices, placed.triangles)
    nets = hold_networks(hold_output(chair, standing_take(chair, SKELETON)), noise=1e-6)
    result = synthesize(nets, SynthesisRequest(chair, (ContactGoal((0.0, 0.0, SEAT_TOP), FREE),), start=take,
                                               seconds=0.3, skeleton=SKELETON))
    extended, new = extend_motion(take, result.motion)
    np.testing.assert_array_equal(extended.poses[new], result.motion.poses)
    np.testing.assert_array_equal(extended.time[new], result.motion.time)
    np.testing.assert_array_equal(extended.poses[: take.frame_count], take.poses)
