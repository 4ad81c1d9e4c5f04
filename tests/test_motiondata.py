"""Unity MotionData clips (ingest/motiondata.py) on the format fixture of ../shared/data/formats.

The fixture (its README): 24 frames at 30 Hz of a procedural figure sitting down, the pelvis from
0.95 m to 0.58 m, the ankles kept in place, facing +z in Unity with its left on -x; its first
frame is a T-pose with every world rotation the identity. The expectations are independent of the
reader: bone positions are read here with UnityPy directly and converted with the axis change
written out by hand (our x = Unity z, y = -Unity x, z = Unity y). Variants of the clip (other
sequences, contacts, damaged values) are made here by editing its type trees with UnityPy.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import cli
from body.motion import load_motion
from body.retarget import skeleton_from_motion
from body.skeleton import REST_TO_WORLD, forward_kinematics, pose_to_matrices
from core.conventions import FOOT_CONTACTS, SMPL_JOINTS
from core.errors import InputError, UsageError
from ingest.motion_files import input_kind, read_motion
from jobs.convert import convert_file

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT.parent / "shared" / "data" / "formats" / "motiondata_fixture.asset"
J = {name: i for i, name in enumerate(SMPL_JOINTS)}
BONE = {**{name: name for name in SMPL_JOINTS[:22]}, "left_hand": "left_middle1", "right_hand": "right_middle1"}
MOTIONDATA_ID = 11400000  # the MotionData object's path id in the fixture


@pytest.fixture
def clip() -> Path:
    if not FIXTURE.is_file():
        pytest.skip(f"the MotionData fixture is not at {FIXTURE} (the ../shared folder beside the project is absent)")
    pytest.importorskip("UnityPy", reason="UnityPy is the unity extra (make test installs it)")
    return FIXTURE


def _trees(path: Path):
    import UnityPy

    env = UnityPy.load(str(path))
    objects = {o.path_id: o for o in env.objects}
    return env, objects, {pid: o.read_typetree() for pid, o in objects.items()}


def _edited(src: Path, dst: Path, edit) -> Path:
    """A copy of ``src`` with its type trees changed by ``edit(trees)`` (a tree it pops is deleted)."""
    env, objects, trees = _trees(src)
    edit(trees)
    for pid, obj in objects.items():
        if pid in trees:
            obj.save_typetree(trees[pid])
        else:
            del env.file.objects[pid]
    dst.write_bytes(env.file.save())
    return dst


def _clip_positions(path: Path) -> np.ndarray:
    """(T, 24, 3) the clip's bone positions of the SMPL joints, in our frame, read independently."""
    _, _, trees = _trees(path)
    data = trees[MOTIONDATA_ID]
    names = [b["Name"] for b in data["Source"]["Bones"]]
    unity = np.array([[[w["e03"], w["e13"], w["e23"]] for w in (f["World"][names.index(BONE[j])] for j in SMPL_JOINTS)]
                      for f in data["Frames"]])
    return np.stack([unity[..., 2], -unity[..., 0], unity[..., 1]], axis=-1)


def _read(path, **kw):
    from ingest.motiondata import read_motiondata

    return read_motiondata(path, **kw)


# ---- the axis change ----------------------------------------------------------------------------
def test_unity_to_world_is_a_reflection_that_stands_unitys_forward_on_our_x():
    from ingest.motiondata import UNITY_TO_WORLD as M

    np.testing.assert_array_equal(M, [[0, 0, 1], [-1, 0, 0], [0, 1, 0]])
    assert np.linalg.det(M) == pytest.approx(-1.0)
    np.testing.assert_array_equal(M @ M.T, np.eye(3))
    np.testing.assert_array_equal(M @ [0, 0, 1], [1, 0, 0])  # Unity forward -> +x
    np.testing.assert_array_equal(M @ [-1, 0, 0], [0, 1, 0])  # Unity left (-x) -> +y
    np.testing.assert_array_equal(M @ [0, 1, 0], [0, 0, 1])  # up -> +z
    # the rig at identity is SMPL's rest: M^T REST_TO_WORLD is Unity's x negated
    np.testing.assert_array_equal(M.T @ REST_TO_WORLD, np.diag([-1, 1, 1]))
    # any Unity rotation becomes a proper one
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r = q * np.sign(np.linalg.det(q))
    assert np.linalg.det(M @ r @ M.T) == pytest.approx(1.0)


# ---- the fixture ----------------------------------------------------------------------------------
def test_fixture_is_24_frames_at_30hz_sitting_down_with_the_ankles_in_place(clip):
    c = _read(clip)
    m = c.motion
    assert m.frame_count == 24 and m.mocap_framerate == 30.0
    np.testing.assert_allclose(m.time, np.arange(24) / 30.0, atol=1e-12)
    np.testing.assert_array_equal(c.frames, np.arange(1, 25))
    assert c.sequence == (1, 24) and c.sequence_count == 1 and c.name == "fixture"
    pelvis = m.joints[:, J["pelvis"], 2]
    assert pelvis[0] == pytest.approx(0.95, abs=1e-6) and pelvis[-1] == pytest.approx(0.58, abs=0.005)
    assert np.all(np.diff(pelvis) <= 1e-9)  # down all the way
    np.testing.assert_allclose(m.trans, m.joints[:, 0], atol=1e-12)  # trans is the pelvis
    for ankle in ("left_ankle", "right_ankle"):
        track = m.joints[:, J[ankle]]
        assert np.linalg.norm(track - track[0], axis=-1).max() < 1e-3, ankle
        assert 0.0 < track[0, 2] < 0.1  # just above the floor


def test_the_motions_joints_are_the_clips_bone_positions_within_a_millimetre(clip):
    c = _read(clip)
    expected = _clip_positions(clip)
    error = np.linalg.norm(c.motion.joints - expected, axis=-1)
    assert error.max() < 1e-3
    assert c.joint_error_m == pytest.approx(error.max(), abs=1e-9)
    # the joints are FK of the Motion's own poses on its own skeleton, so they are consistent
    again = forward_kinematics(skeleton_from_motion(c.motion), c.motion.poses, c.motion.trans).positions
    np.testing.assert_allclose(again, c.motion.joints, atol=1e-9)


def test_the_body_faces_plus_x_with_its_left_on_plus_y(clip):
    m = _read(clip).motion
    first = m.joints[0]
    for part in ("hip", "collar", "shoulder", "wrist", "hand", "ankle"):
        assert first[J[f"left_{part}"], 1] > first[J[f"right_{part}"], 1] + 0.05, part  # left on +y
    for side in ("left", "right"):
        assert first[J[f"{side}_foot"], 0] > first[J[f"{side}_ankle"], 0] + 0.05  # toes ahead, along +x
    # the first frame is the rig's T-pose at identity: the zero pose (every joint but the root), the
    # root rotation REST_TO_WORLD, standing upright facing +x
    np.testing.assert_allclose(m.poses[0, 3:], 0.0, atol=1e-6)
    root = forward_kinematics(skeleton_from_motion(m), m.poses).rotations[:, 0]
    np.testing.assert_allclose(root[0], REST_TO_WORLD, atol=1e-6)
    np.testing.assert_allclose(root[0] @ [0, 0, 1], [1, 0, 0], atol=1e-6)  # body forward (z) is world +x
    # sitting down, the pelvis goes back (-x) and the thighs end up pointing forward
    assert m.trans[-1, 0] < m.trans[0, 0] - 0.3
    thigh = m.joints[-1, J["left_knee"]] - m.joints[-1, J["left_hip"]]
    assert thigh[0] / np.linalg.norm(thigh) > 0.99


def test_rotations_are_proper_and_relative_to_the_rigs_t_pose(clip):
    m = _read(clip).motion
    for rotations in (pose_to_matrices(m.poses), forward_kinematics(skeleton_from_motion(m), m.poses).rotations):
        np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
        np.testing.assert_allclose(np.swapaxes(rotations, -1, -2) @ rotations, np.broadcast_to(np.eye(3), rotations.shape),
                                   atol=1e-9)
    local = pose_to_matrices(m.poses)
    # the fixture's last hip rotation turns the thigh ~86 deg about the body's left axis (flexion),
    # and the knee (its world rotation the identity) bends it back by as much
    angle = np.degrees(np.arccos(np.clip((np.trace(local[-1, J["left_hip"]]) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(np.degrees(np.arccos(0.0707)), abs=0.5)
    axis = local[-1, J["left_hip"]] - local[-1, J["left_hip"]].T
    assert abs(axis[2, 1]) > 0.9  # about body x (left)
    np.testing.assert_allclose(local[-1, J["left_knee"]], local[-1, J["left_hip"]].T, atol=1e-6)


def test_style_contact_and_goal_modules_are_kept_beside_the_motion(clip):
    c = _read(clip)
    _, _, trees = _trees(clip)
    style = next(t for t in trees.values() if "Functions" in t and "GoalFrame" not in t)
    assert list(c.styles) == ["Idle", "Walk", "Sit"]
    for function in style["Functions"]:
        np.testing.assert_allclose(c.styles[function["Name"]], function["Values"])
    assert sum(c.dominant_styles().values()) == 24
    assert set(c.contacts) == {"pelvis", "left_wrist", "right_wrist", "left_ankle", "right_ankle"}
    assert all(v.shape == (24,) for v in c.contacts.values())
    # the fixture's stored contacts are a pattern below 0.5: no contact, and that is known
    assert c.motion.contact_source == "motiondata" and not c.motion.foot_contacts.any()
    assert c.goal is not None and list(c.goal.actions) == ["Idle", "Walk", "Sit"] and c.goal.frame_index == 438
    assert c.goal.joints.shape == (24, 3) and len(c.goal.props) == 24
    assert set(c.modules) == {"root", "timeseries", "style", "contact", "goal"}
    assert "clip 'fixture'" in c.motion.source and "frames 1-24" in c.motion.source


def test_foot_contacts_come_from_the_ankle_sensors(clip, tmp_path):
    left = (np.arange(24) < 12).astype(float)  # the left foot planted for the first half

    def contacts(trees):
        data = trees[MOTIONDATA_ID]
        names = [b["Name"] for b in data["Source"]["Bones"]]
        module = next(t for t in trees.values() if "Sensors" in t)
        for sensor in module["Sensors"]:
            name = names[sensor["Bone"]]
            sensor["RegularContacts"] = list(left) if name == "left_ankle" else [1.0 if name == "right_ankle" else 0.0] * 24

    c = _read(_edited(clip, tmp_path / "contacts.asset", contacts))
    flags = c.motion.foot_contacts
    assert c.motion.contact_source == "motiondata"
    for k, contact in enumerate(FOOT_CONTACTS):
        np.testing.assert_array_equal(flags[:, k], left > 0.5 if contact.startswith("left") else np.ones(24, bool))
    assert c.contact_flags["pelvis"].sum() == 0 and c.summary()["contacts"]["left_ankle"] == 12

    def no_feet(trees):
        module = next(t for t in trees.values() if "Sensors" in t)
        module["Sensors"] = [s for s in module["Sensors"] if s["Bone"] in (0, 15, 39)]  # pelvis and wrists only

    c = _read(_edited(clip, tmp_path / "no_feet.asset", no_feet))
    assert c.motion.contact_source == "" and not c.motion.contacts_known
    assert set(c.contacts) == {"pelvis", "left_wrist", "right_wrist"}


def test_the_sequence_picks_the_frames_used(clip, tmp_path):
    def two(trees):
        trees[MOTIONDATA_ID]["Sequences"] = [{"Start": 5, "End": 20}, {"Start": 1, "End": 10}]

    path = _edited(clip, tmp_path / "two.asset", two)
    whole = _read(clip).motion
    c = _read(path)
    assert c.sequence == (5, 20) and c.motion.frame_count == 16 and c.sequence_count == 2
    np.testing.assert_array_equal(c.frames, np.arange(5, 21))
    np.testing.assert_allclose(c.motion.time, np.arange(16) / 30.0, atol=1e-12)
    np.testing.assert_allclose(c.motion.joints, whole.joints[4:20], atol=1e-6)  # offsets averaged over other frames
    np.testing.assert_allclose(c.styles["Sit"], _read(clip).styles["Sit"][4:20])
    second = _read(path, sequence=1)
    assert second.sequence == (1, 10) and second.motion.frame_count == 10
    with pytest.raises(UsageError, match="sequence 2 does not exist"):
        _read(path, sequence=2)

    def outside(trees):
        trees[MOTIONDATA_ID]["Sequences"] = [{"Start": 3, "End": 30}]

    with pytest.raises(InputError, match=r"outside\.asset: Sequences\[0\] \(frames 3-30\) is not within the clip's frames 1-24"):
        _read(_edited(clip, tmp_path / "outside.asset", outside))


def test_another_skeleton_keeps_the_rotations_and_the_pelvis(clip):
    from ingest.motion_files import SkeletonSpec

    own = read_motion(clip)
    other = read_motion(clip, SkeletonSpec("height", "1.75"))
    np.testing.assert_allclose(other.poses, own.poses, atol=1e-12)
    np.testing.assert_allclose(other.joints[:, 0], own.joints[:, 0], atol=1e-12)
    assert np.abs(other.joints - own.joints).max() > 0.01
    assert "skeleton height:1.75" in other.source


# ---- convert --------------------------------------------------------------------------------------
def test_convert_to_npz_and_bvh_round_trips_through_the_projects_readers(clip, tmp_path):
    assert input_kind(clip) == "motiondata"
    motion = _read(clip).motion
    summary = convert_file(clip, tmp_path / "clip.npz")
    assert summary["frames"] == 24 and summary["clip"] == "fixture" and summary["sequence"] == [1, 24]
    assert set(summary["styles"]) == {"Idle", "Walk", "Sit"} and summary["joint_error_mm"] < 1.0
    back = load_motion(tmp_path / "clip.npz")
    for key in ("poses", "trans", "joints", "time", "foot_contacts"):
        np.testing.assert_array_equal(getattr(back, key), getattr(motion, key))
    assert back.contact_source == "motiondata" and back.source == motion.source

    assert cli.main(["convert", str(clip), str(tmp_path / "clip.bvh")]) == 0
    convert_file(tmp_path / "clip.bvh", tmp_path / "again.npz")  # the SMPL rig's names pick the smpl map
    again = load_motion(tmp_path / "again.npz")
    assert again.frame_count == 24 and again.mocap_framerate == pytest.approx(30.0)
    np.testing.assert_allclose(again.joints, motion.joints, atol=1e-5)
    ra = forward_kinematics(skeleton_from_motion(motion), motion.poses).rotations
    rb = forward_kinematics(skeleton_from_motion(again), again.poses).rotations
    np.testing.assert_allclose(rb, ra, atol=1e-6)


# ---- errors ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("case, match", [
    ("truncated", r"bad\.asset: UnityPy cannot read it: it is truncated: its header says 117304 bytes"),
    ("garbage", r"bad\.asset: UnityPy cannot read it: it is no Unity serialised file"),
    ("empty", r"bad\.asset: UnityPy cannot read it"),
    ("yaml", r"bad\.asset: UnityPy cannot read it: it is a Unity YAML \(text\) asset"),
])
def test_a_file_unitypy_cannot_read_is_an_input_error_naming_it_and_nothing_is_written(clip, tmp_path, case, match):
    data = clip.read_bytes()
    blob = {"truncated": data[: len(data) // 2], "garbage": bytes(range(256)) * 40, "empty": b"",
            "yaml": b"%YAML 1.1\n%TAG !u! tag:unity3d.com,2011:\n--- !u!114 &11400000\nMonoBehaviour:\n"}[case]
    bad = tmp_path / "bad.asset"
    bad.write_bytes(blob)
    with pytest.raises(InputError, match=match):
        convert_file(bad, tmp_path / "out.npz")
    assert not (tmp_path / "out.npz").exists()


def _nan(trees):
    trees[MOTIONDATA_ID]["Frames"][6]["World"][7]["e13"] = float("nan")  # right_ankle, frame Index 7


def _rename(trees):
    trees[MOTIONDATA_ID]["Source"]["Bones"][19]["Name"] = "LeftMiddle1"


def _shear(trees):
    trees[MOTIONDATA_ID]["Frames"][2]["World"][0]["e01"] = 40.0  # pelvis, frame 3: a column leans over


def _mirror(trees):
    trees[MOTIONDATA_ID]["Frames"][4]["World"][9]["e00"] = -100.0  # spine1, frame 5: x axis flipped


@pytest.mark.parametrize("edit, match", [
    (lambda trees: trees.pop(MOTIONDATA_ID), r"bad\.asset: the file holds no MotionData object"),
    (_rename, r"bad\.asset: the MotionData has no bones named left_middle1 \(SMPL-X names"),
    (_nan, r"bad\.asset: bone right_ankle has a World matrix holding nan at frame 7"),
    (_shear, r"bad\.asset: bone pelvis has a World matrix that is no rotation times a scale at frame 3"),
    (_mirror, r"bad\.asset: bone spine1 has a mirroring World matrix \(negative determinant\) at frame 5"),
])
def test_bad_content_is_an_input_error_naming_the_file(clip, tmp_path, edit, match):
    bad = _edited(clip, tmp_path / "bad.asset", edit)
    with pytest.raises(InputError, match=match):
        convert_file(bad, tmp_path / "out.bvh")
    assert not (tmp_path / "out.bvh").exists()


def test_without_unitypy_the_error_says_how_to_install_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "UnityPy", None)  # import UnityPy raises ImportError
    path = tmp_path / "clip.asset"
    path.write_bytes(b"")
    with pytest.raises(UsageError, match=r"needs UnityPy: pip install 'couch-mocap\[unity\]'"):
        convert_file(path, tmp_path / "out.npz")
