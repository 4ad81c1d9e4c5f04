"""BVH from the CMU motion capture database: both common releases, their units and the added T-pose.

The real clips (../shared/data/real/cmu, README there) are B. Hahne's MotionBuilder-friendly release:
14_27 "sit on high stool, stand up" (standing to ~2 s, seated ~2.5-9.5 s, standing and stepping,
seated again from ~13.5 s) and 07_01, a straight walk. Expectations on them come from the file
itself (its own forward kinematics, its End Sites) and from what the clips show, never from the
converter's own output. Synthetic rigs cover the release detection, the Daz-friendly release,
--unit, --height and --first-frame without the shared data.
"""
from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

import cli
from body.contacts import ContactSettings, motion_contacts
from body.motion import load_motion
from body.retarget import (
    CMU_DAZ,
    CMU_DAZ_BVH_MAP,
    CMU_MB_BVH_MAP,
    CMU_MOTIONBUILDER,
    bvh_release,
    motion_from_bvh,
    motion_to_smpl_bvh,
    resolve_joint_map,
)
from body.rig import Bvh, BvhJoint
from body.skeleton import REST_TO_WORLD, pose_to_matrices
from core.conventions import SMPL_JOINTS
from core.errors import InputError, UsageError
from core.rotations import matrix_to_quat, quat_angle_between
from ingest.bvh import read_bvh, write_bvh
from ingest.motion_files import read_bvh_motion
from jobs.convert import convert_file

J = {n: i for i, n in enumerate(SMPL_JOINTS)}
CMU_UNIT = 0.0254 / 0.45  # the README: one CMU length unit is 1/0.45 inch
RATE = 120.0
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
ZYX = ("Zrotation", "Yrotation", "Xrotation")


def _file_to_world(p: np.ndarray) -> np.ndarray:
    """A CMU file point (Y up, the T-pose facing +Z, left +X) in the Motion's world (Z up, facing +x, left +y)."""
    return np.stack([p[..., 2], p[..., 0], p[..., 1]], axis=-1)


def _window(motion, start_s: float, stop_s: float) -> np.ndarray:
    return (motion.time >= start_s) & (motion.time < stop_s)


def _pose_error(a: np.ndarray, b: np.ndarray) -> float:
    qa, qb = (matrix_to_quat(pose_to_matrices(p)) for p in (a, b))
    return float(quat_angle_between(qa, qb).max())


# ---- the real clips -------------------------------------------------------------------------------
@pytest.fixture
def clip_14_27(real_data):
    return real_data / "cmu" / "14_27.bvh"


@pytest.fixture
def clip_07_01(real_data):
    return real_data / "cmu" / "07_01.bvh"


def _bvh_world(path):
    """The file's own FK in metres and world axes, motion frames only (frame 0 is the added T-pose):
    joint positions (F, J, 3) and End Site positions {joint name: (F, 3)}."""
    bvh = read_bvh(path)
    pose = bvh.global_transforms()
    joints = _file_to_world(pose.positions[1:]) * CMU_UNIT
    ends = {bvh.names[j]: _file_to_world(p[1:]) * CMU_UNIT for j, p in pose.end_sites.items()}
    return bvh, joints, ends


# 14_27's spells (README): standing until ~2 s and again ~10-12 s after standing up; seated ~3-9 s and after ~14 s.
STANDING_14_27 = ((0.0, 2.0), (10.0, 12.0))
SEATED_14_27 = ((3.0, 9.0), (14.0, 17.9))


def test_cmu_map_reads_the_motionbuilder_release_in_cmu_units_without_its_tpose(clip_14_27, tmp_path):
    out = tmp_path / "14_27.npz"
    summary = convert_file(clip_14_27, out, joint_map="cmu")
    assert summary["release"] == "cmu-motionbuilder" and summary["joint_map"] == "cmu-motionbuilder"
    assert summary["unit"] == "cmu" and summary["unit_from"] == "release"
    assert summary["metres_per_unit"] == pytest.approx(CMU_UNIT, rel=1e-12)
    assert summary["first_frame"] == "rest"
    motion = load_motion(out)
    assert motion.frame_count == read_bvh(clip_14_27).frame_count - 1 == 2152
    assert motion.mocap_framerate == pytest.approx(RATE, rel=1e-4) and motion.time[0] == 0.0
    assert "cmu-motionbuilder" in motion.source and "T-pose" in motion.source and "unit cmu" in motion.source
    # without --map the joint names choose the same
    assert convert_file(clip_14_27, tmp_path / "auto.npz")["joint_map"] == "cmu-motionbuilder"


def test_motion_joints_sit_on_the_bvhs_own_joints_in_metres_on_every_frame(clip_14_27, clip_07_01):
    for path in (clip_14_27, clip_07_01):
        bvh, bvh_joints, _ = _bvh_world(path)
        motion = motion_from_bvh(bvh, "cmu", where=str(path))
        for bvh_name, smpl_name in CMU_MB_BVH_MAP.items():
            error = np.linalg.norm(motion.joints[:, J[smpl_name]] - bvh_joints[:, bvh.names.index(bvh_name)], axis=-1)
            # SMPL's neck and head hang rigidly off the thorax, CMU bends its lower neck against it
            # (body/retarget.py, CMU_MB_BVH_MAP): measured 3.9 cm (14_27) and 2.4 cm (07_01) at most
            bound = 0.04 if smpl_name in ("neck", "head") else 1e-6
            assert error.max() < bound, f"{path.name} {smpl_name}: {error.max() * 1000:.2f} mm"


def test_14_27_is_a_person_of_human_size(clip_14_27):
    bvh, bvh_joints, _ = _bvh_world(clip_14_27)
    motion, summary = read_bvh_motion(clip_14_27)
    for start, stop in STANDING_14_27:
        spell = _window(motion, start, stop)
        head = bvh_joints[spell, bvh.names.index("Head"), 2].mean()  # the BVH's own head joint
        assert 1.32 < head < 1.45, f"{start}-{stop} s: head at {head:.3f} m"
        pelvis = motion.joints[spell, J["pelvis"], 2].mean()
        assert 0.95 < pelvis < 1.05, f"{start}-{stop} s: pelvis at {pelvis:.3f} m"
    assert 1.4 < summary["standing_height_m"] < 1.6  # the T-pose, head top to toe


def test_14_27_seated_pelvis_is_5_to_25_cm_below_standing(clip_14_27):
    motion = read_bvh_motion(clip_14_27)[0]
    pelvis = motion.joints[:, J["pelvis"], 2]
    standing = np.mean([pelvis[_window(motion, *w)].mean() for w in STANDING_14_27])
    for spell in SEATED_14_27:
        drop = standing - pelvis[_window(motion, *spell)].mean()
        assert 0.05 < drop < 0.25, f"seated {spell}: {drop:.3f} m below standing"


def test_14_27_feet_reach_the_floor_within_3_cm_while_standing(clip_14_27):
    _, _, ends = _bvh_world(clip_14_27)
    motion = read_bvh_motion(clip_14_27)[0]
    for start, stop in STANDING_14_27:
        spell = _window(motion, start, stop)
        for side in ("Left", "Right"):
            toe_tip = ends[f"{side}ToeBase"][spell, 2]  # the file's End Site beyond the toes
            assert -0.03 < toe_tip.min() < 0.03, f"{side} toe at {toe_tip.min():.3f} m in {start}-{stop} s"
            ball = motion.joints[spell, J[f"{side.lower()}_foot"], 2]  # the Motion's ball of the foot
            assert 0.0 < ball.min() < 0.05, f"{side} ball at {ball.min():.3f} m in {start}-{stop} s"


def test_14_27_contacts_hold_a_foot_down_while_standing_and_none_while_seated_on_the_stool(clip_14_27):
    motion = read_bvh_motion(clip_14_27)[0]
    contacts = motion_contacts(motion).contacts
    left, right = contacts[:, :2].any(axis=1), contacts[:, 2:].any(axis=1)
    for spell in STANDING_14_27:
        rows = _window(motion, *spell)
        assert (left | right)[rows].mean() > 0.95, spell
        assert left[rows].mean() > 0.5 and right[rows].mean() > 0.5, spell  # both feet stand
    for spell in SEATED_14_27:  # on a high stool the feet rest ~25 cm up, off the floor
        assert (left | right)[_window(motion, *spell)].mean() < 0.05, spell


def test_14_27_motion_to_smpl_bvh_and_back_is_within_1e4_rad(clip_14_27, tmp_path):
    motion = read_bvh_motion(clip_14_27)[0]
    path = tmp_path / "smpl.bvh"
    write_bvh(path, motion_to_smpl_bvh(motion))
    back = motion_from_bvh(read_bvh(path), "smpl", where=str(path))
    assert back.frame_count == motion.frame_count  # an SMPL rig's frame 0 is motion
    assert _pose_error(back.poses, motion.poses) < 1e-4
    np.testing.assert_allclose(back.joints, motion.joints, atol=1e-4)


def test_07_01_walk_converts_with_alternating_foot_contacts(clip_07_01):
    motion, summary = read_bvh_motion(clip_07_01)
    assert summary["release"] == "cmu-motionbuilder" and motion.frame_count == 316
    walked = motion.joints[-1, J["pelvis"], :2] - motion.joints[0, J["pelvis"], :2]
    assert 3.3 < np.linalg.norm(walked) < 3.9  # README: about 3.6 m
    assert abs(walked[0]) > 0.95 * np.linalg.norm(walked)  # forward, along the way the T-pose faces
    # The take's floor is not level: a stance foot stands ~5 cm higher at the end of the walk than at its
    # start (right heel 0.048, 0.080, 0.102 m over three steps), so the height band is widened to cover it.
    contacts = motion_contacts(motion, ContactSettings(on_height_m=0.07, off_height_m=0.08)).contacts
    stances = []
    for foot, flags in (("left", contacts[:, :2].any(axis=1)), ("right", contacts[:, 2:].any(axis=1))):
        edges = np.diff(np.r_[0, flags.astype(int), 0])
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        stances += [(start, foot) for start, stop in zip(starts, stops) if stop - start >= 0.1 * RATE]
    feet = [foot for _, foot in sorted(stances)]
    assert len(feet) >= 5, feet
    assert all(a != b for a, b in itertools.pairwise(feet)), feet


# ---- synthetic rigs ---------------------------------------------------------------------------------
def _mb_joints() -> list[BvhJoint]:
    """A MotionBuilder-friendly CMU rig (31 joints, the release's names, hierarchy and channels), in
    CMU units, Y up, facing +Z, legs straight down and arms out at rest."""
    spec = [("Hips", None, (0, 0, 0), None)]
    for s, x in (("L", 1.0), ("R", -1.0)):
        side = "Left" if s == "L" else "Right"
        spec += [(f"{s}HipJoint", "Hips", (0, 0, 0), None), (f"{side}UpLeg", f"{s}HipJoint", (1.6 * x, -1.8, 0.7), None),
                 (f"{side}Leg", f"{side}UpLeg", (0, -7.3, 0), None), (f"{side}Foot", f"{side}Leg", (0, -7.1, 0), None),
                 (f"{side}ToeBase", f"{side}Foot", (0, -0.6, 2.1), (0, 0, 1.1))]
    spec += [("LowerBack", "Hips", (0, 0, 0), None), ("Spine", "LowerBack", (0, 2.1, -0.2), None),
             ("Spine1", "Spine", (0, 2.1, 0), None), ("Neck", "Spine1", (0, 0, 0), None),
             ("Neck1", "Neck", (0, 1.6, 0.3), None), ("Head", "Neck1", (0, 1.65, -0.3), (0, 1.7, -0.1))]
    for s, x in (("L", 1.0), ("R", -1.0)):
        side = "Left" if s == "L" else "Right"
        spec += [(f"{side}Shoulder", "Spine1", (0, 0, 0), None), (f"{side}Arm", f"{side}Shoulder", (3.5 * x, 0.7, -0.5), None),
                 (f"{side}ForeArm", f"{side}Arm", (5.3 * x, 0, 0), None), (f"{side}Hand", f"{side}ForeArm", (3.5 * x, 0, 0), None),
                 (f"{side}FingerBase", f"{side}Hand", (0, 0, 0), None),
                 (f"{side}HandIndex1", f"{side}FingerBase", (0.6 * x, 0, 0), (0.5 * x, 0, 0)),
                 (f"{s}Thumb", f"{side}FingerBase", (0, 0, 0), (0.47 * x, 0, 0.47))]
    names = [n for n, *_ in spec]
    return [BvhJoint(n, -1 if p is None else names.index(p), np.array(o, float), ROOT_CHANNELS if p is None else ZYX,
                     None if e is None else np.array(e, float)) for n, p, o, e in spec]


def _mb_tpose(joints: list[BvhJoint], hips_up: float = 17.6) -> np.ndarray:
    """The converter's T-pose row (READMEFIRST-cgspeed.txt, 2010): the root unrotated, neck, upper
    neck and head turned -16, 21 and 11 deg about X, the upper arms 8 deg down about Z."""
    row = np.zeros(sum(len(j.channels) for j in joints))
    start = {j.name: sum(len(k.channels) for k in joints[:i]) for i, j in enumerate(joints)}
    row[1] = hips_up
    for name, deg in (("Neck", -16.0), ("Neck1", 21.0), ("Head", 11.0)):
        row[start[name] + 2] = deg  # Xrotation, the third of Z Y X
    row[start["LeftArm"]], row[start["RightArm"]] = -8.0, 8.0
    return row


def _mb_bvh(rows) -> Bvh:
    return Bvh(_mb_joints(), 1 / RATE, np.array(rows, float))


def _daz_bvh(frames: int = 2, hip_up: float = 90.0) -> Bvh:
    """A Daz-friendly CMU rig in cm (hip, abdomen, chest ..., lButtock, lThigh ...), Y up, facing +Z:
    the head End Site 85 cm above the hip, the foot End Sites 90 cm below it (175 cm tall)."""
    spec = [("hip", None, (0, 0, 0), None), ("abdomen", "hip", (0, 10, 0), None), ("chest", "abdomen", (0, 25, 0), None),
            ("neck", "chest", (0, 20, 0), None), ("head", "neck", (0, 10, 0), (0, 20, 0))]
    for s, x in (("l", 1.0), ("r", -1.0)):  # depth first: the arms under chest, then the legs under hip
        spec += [(f"{s}Collar", "chest", (3 * x, 15, 0), None), (f"{s}Shldr", f"{s}Collar", (15 * x, 0, 0), None),
                 (f"{s}ForeArm", f"{s}Shldr", (28 * x, 0, 0), None), (f"{s}Hand", f"{s}ForeArm", (25 * x, 0, 0), (18 * x, 0, 0))]
    for s, x in (("l", 1.0), ("r", -1.0)):
        spec += [(f"{s}Buttock", "hip", (9 * x, 0, 0), None), (f"{s}Thigh", f"{s}Buttock", (0, -5, 0), None),
                 (f"{s}Shin", f"{s}Thigh", (0, -40, 0), None), (f"{s}Foot", f"{s}Shin", (0, -40, 0), (0, -5, 12))]
    names = [n for n, *_ in spec]
    joints = [BvhJoint(n, -1 if p is None else names.index(p), np.array(o, float),
                       ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation") if p is None
                       else ("Zrotation", "Xrotation", "Yrotation"), None if e is None else np.array(e, float))
              for n, p, o, e in spec]
    motion = np.zeros((frames, 6 + 3 * (len(joints) - 1)))
    motion[:, 1] = hip_up
    return Bvh(joints, 1 / RATE, motion)


def test_releases_are_told_apart_by_their_joint_names():
    tpose = _mb_tpose(_mb_joints())
    assert bvh_release(_mb_bvh([tpose, tpose])) is CMU_MOTIONBUILDER
    assert bvh_release(_daz_bvh()) is CMU_DAZ
    # a rig sharing only some of the names (no LHipJoint connector) is not taken for the release
    joints = [j if j.name != "LHipJoint" else BvhJoint("LeftHip", j.parent, j.offset, j.channels) for j in _mb_joints()]
    assert bvh_release(Bvh(joints, 1 / RATE, np.array([tpose]))) is None


def test_cmu_preset_picks_whichever_cmu_release_fits_the_file():
    tpose = _mb_tpose(_mb_joints())
    mb, daz = _mb_bvh([tpose, tpose]), _daz_bvh()
    assert resolve_joint_map("cmu", mb) == CMU_MB_BVH_MAP and resolve_joint_map(None, mb) == CMU_MB_BVH_MAP
    assert resolve_joint_map("cmu", daz) == CMU_DAZ_BVH_MAP and resolve_joint_map(None, daz) == CMU_DAZ_BVH_MAP
    with pytest.raises(UsageError, match="joint names"):
        resolve_joint_map("cmu")  # which release needs a file to look at


def test_the_release_is_read_in_cmu_units_and_a_guessed_unit_is_named_in_the_source():
    tpose = _mb_tpose(_mb_joints(), hips_up=17.6)
    mb = motion_from_bvh(_mb_bvh([tpose, tpose]), "cmu", where="mb.bvh")
    assert mb.joints[0, J["pelvis"], 2] == pytest.approx(17.6 * CMU_UNIT, abs=1e-12)  # 0.99 m, not 0.18 m
    assert "unit cmu" in mb.source and "guessed" not in mb.source
    daz = motion_from_bvh(_daz_bvh(), "cmu", where="daz.bvh")
    assert daz.joints[0, J["pelvis"], 2] == pytest.approx(0.9, abs=1e-12)
    assert daz.source.startswith("bvh:daz.bvh") and "unit cm guessed" in daz.source and "cmu-daz" in daz.source


def test_the_converters_tpose_frame_is_the_rest_pose_and_left_out_of_the_motion():
    tpose = _mb_tpose(_mb_joints())
    later = tpose.copy()
    later[0] = 5.0  # the same pose 5 units further along X
    motion = motion_from_bvh(_mb_bvh([tpose, tpose, later]), where="mb.bvh")
    assert motion.frame_count == 2 and "T-pose" in motion.source
    # the T-pose is SMPL's zero pose on the rig's own skeleton: upright, facing +x, no joint turned
    rotations = pose_to_matrices(motion.poses)
    np.testing.assert_allclose(rotations[:, 0], np.broadcast_to(REST_TO_WORLD, (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(rotations[:, 1:], np.broadcast_to(np.eye(3), (2, 23, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(motion.joints[1] - motion.joints[0], np.broadcast_to([0, 5 * CMU_UNIT, 0], (24, 3)),
                               atol=1e-12)  # file +X is the body's left, world +y
    # measured against all channels zero instead, the same frames turn the neck by -16 + 21, the head
    # by 11 and the upper arm by 8 deg (the T-pose's rotations, relative to each joint's parent)
    kept = motion_from_bvh(_mb_bvh([tpose, tpose, later]), first_frame="motion", where="mb.bvh")
    assert kept.frame_count == 3
    local = matrix_to_quat(pose_to_matrices(kept.poses)[0])
    turned = np.rad2deg(quat_angle_between(local, np.broadcast_to([1.0, 0, 0, 0], local.shape)))
    np.testing.assert_allclose(turned[[J["neck"], J["head"], J["left_shoulder"]]], [5.0, 11.0, 8.0], atol=1e-9)


def test_a_first_frame_that_is_not_the_tpose_stays_motion_and_the_source_says_why():
    tpose = _mb_tpose(_mb_joints())
    captured = tpose.copy()
    captured[3] = 12.0  # the root turned: a captured frame, not the converter's T-pose
    motion = motion_from_bvh(_mb_bvh([captured, tpose]), where="trimmed.bvh")
    assert motion.frame_count == 2 and "kept as motion" in motion.source
    wide = tpose.copy()
    wide[9] = -40.0  # a thigh well past the T-pose's 21 deg
    assert motion_from_bvh(_mb_bvh([wide, tpose]), where="t.bvh").frame_count == 2


def test_first_frame_option_overrides_the_detection_and_refuses_a_file_with_nothing_after_it():
    daz = motion_from_bvh(_daz_bvh(frames=3), first_frame="rest", where="daz.bvh")
    assert daz.frame_count == 2 and "as asked" in daz.source
    assert motion_from_bvh(_daz_bvh(frames=3), where="daz.bvh").frame_count == 3  # Daz: no T-pose frame
    with pytest.raises(InputError, match="one.bvh"):
        motion_from_bvh(_daz_bvh(frames=1), first_frame="rest", where="one.bvh")
    with pytest.raises(UsageError, match="first frame"):
        motion_from_bvh(_daz_bvh(), first_frame="tpose")


def test_unit_option_reads_a_bvh_input_and_still_shapes_a_written_bvh(tmp_path):
    tpose = _mb_tpose(_mb_joints(), hips_up=17.6)
    src = tmp_path / "mb.bvh"
    write_bvh(src, _mb_bvh([tpose, tpose]))
    for unit, metres in (("cm", 0.01), ("m", 1.0), ("cmu", CMU_UNIT), ("0.0254", 0.0254)):
        summary = convert_file(src, tmp_path / f"{unit}.npz", unit=unit)
        assert summary["unit_from"] == "given" and summary["metres_per_unit"] == pytest.approx(metres)
        pelvis = load_motion(tmp_path / f"{unit}.npz").joints[0, J["pelvis"], 2]
        assert pelvis == pytest.approx(17.6 * metres, rel=1e-9), unit
    # .bvh -> .bvh: IN:OUT; the SMPL rig written in metres has its pelvis 0.99 m up
    convert_file(src, tmp_path / "smpl_m.bvh", unit="cmu:m")
    written = read_bvh(tmp_path / "smpl_m.bvh")
    assert written.motion[0, 1] == pytest.approx(17.6 * CMU_UNIT, abs=1e-6)
    convert_file(src, tmp_path / "smpl_cm.bvh")  # one .bvh -> .bvh default: the output in cm
    assert read_bvh(tmp_path / "smpl_cm.bvh").motion[0, 1] == pytest.approx(17.6 * CMU_UNIT * 100, abs=1e-6)
    for bad in ({"unit": "inch"}, {"unit": "-2"}, {"unit": "cm:m", "target": tmp_path / "x.npz"}):
        with pytest.raises(UsageError):
            convert_file(src, bad.pop("target", tmp_path / "x.bvh"), **bad)


def test_height_scales_any_rig_to_its_standing_height(tmp_path):
    src = tmp_path / "daz.bvh"
    write_bvh(src, _daz_bvh())
    summary = convert_file(src, tmp_path / "tall.npz", height=1.8)
    # the figure is 175 cm from head End Site to foot End Sites, the hip 90 units up
    assert summary["unit_from"] == "height" and summary["standing_height_m"] == pytest.approx(1.8)
    assert summary["metres_per_unit"] == pytest.approx(1.8 / 175.0)
    assert load_motion(tmp_path / "tall.npz").joints[0, J["pelvis"], 2] == pytest.approx(90 * 1.8 / 175.0)
    with pytest.raises(UsageError, match="--height"):
        convert_file(src, tmp_path / "x.npz", height=1.8, unit="cm")
    with pytest.raises(UsageError):
        convert_file(src, tmp_path / "x.npz", height=12.0)
    with pytest.raises(UsageError, match="--height"):
        convert_file(tmp_path / "tall.npz", tmp_path / "again.npz", height=1.8)
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "again.npz").exists()


def test_cli_convert_takes_unit_height_and_first_frame_for_a_bvh(tmp_path, capsys):
    tpose = _mb_tpose(_mb_joints())
    src = tmp_path / "mb.bvh"
    write_bvh(src, _mb_bvh([tpose, tpose, tpose]))
    assert cli.main(["convert", str(src), str(tmp_path / "a.npz"), "--map", "cmu", "--first-frame", "motion"]) == 0
    summary = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
    assert summary["frames"] == 3 and summary["unit"] == "cmu" and summary["first_frame"] == "motion"
    assert cli.main(["convert", str(src), str(tmp_path / "b.npz"), "--height", "1.7"]) == 0
    assert json.loads(capsys.readouterr().err.strip().splitlines()[-1])["standing_height_m"] == pytest.approx(1.7)
    assert cli.main(["convert", str(src), str(tmp_path / "c.npz"), "--height", "1.7", "--unit", "cm"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "c.npz").exists()
