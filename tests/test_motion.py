"""The Motion type and its npz: round trips, bad files, SMPL/SMPL+H layouts, resampling."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from body import motion as motion_module
from body.motion import Motion, load_motion, save_motion, smpl_to_smplh, smplh_to_smpl, with_provenance_name
from body.skeleton import forward_kinematics, skeleton_from_height
from core.errors import InputError, UsageError


def _motion(t=30, fps=60.0, dim=72, seed=0):
    rng = np.random.default_rng(seed)
    poses = rng.normal(0, 0.4, (t, dim))
    trans = rng.normal(size=(t, 3))
    joints = forward_kinematics(skeleton_from_height(1.7), poses[:, :72] if dim == 72 else smplh_to_smpl(poses), trans).positions
    contacts = rng.random((t, 4)) > 0.5
    valid = np.ones(t, bool)
    valid[5] = False
    prov = np.zeros(t, np.int8)
    prov[5] = 1
    return Motion(poses=poses, trans=trans, joints=np.array(joints), time=np.arange(t) / fps, betas=rng.normal(size=16),
                  gender="female", foot_contacts=contacts, valid=valid, source="test", provenance=prov,
                  provenance_names=("measured", "interpolated"))


def _assert_same(a: Motion, b: Motion):
    for key in ("poses", "trans", "joints", "time", "betas", "foot_contacts", "valid", "provenance"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert (a.gender, a.source, a.provenance_names, a.mocap_framerate, a.contact_source) == \
        (b.gender, b.source, b.provenance_names, b.mocap_framerate, b.contact_source)


@pytest.mark.parametrize("dim", [72, 156])
def test_npz_round_trip_is_lossless_and_plain_numpy_reads_the_amass_keys(tmp_path, dim):
    m = _motion(dim=dim)
    path = tmp_path / "take.npz"
    save_motion(m, path)
    _assert_same(load_motion(path), m)
    with np.load(path, allow_pickle=False) as npz:
        assert npz["poses"].shape == (30, dim) and npz["trans"].shape == (30, 3)
        assert str(npz["gender"]) == "female" and float(npz["mocap_framerate"]) == pytest.approx(60.0)
        assert npz["joints"].shape == (30, 24, 3) and npz["foot_contacts"].dtype == bool
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left beside it


def test_failed_write_leaves_the_existing_file_whole_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "take.npz"
    save_motion(_motion(), path)
    before = path.read_bytes()

    def broken(f, **arrays):
        f.write(b"PK half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(motion_module.np, "savez", broken)
    with pytest.raises(OSError):
        save_motion(_motion(seed=1), path)
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]


def _write(path, **changes):
    arrays = _motion().to_arrays()
    arrays.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del arrays[key]
    np.savez(path, **arrays)
    return path


def test_nan_in_a_key_names_the_file_key_and_frame(tmp_path):
    trans = _motion().trans.copy()
    trans[17, 1] = np.nan
    with pytest.raises(InputError, match=r"bad\.npz: key 'trans' has a non-finite value at frame 17"):
        load_motion(_write(tmp_path / "bad.npz", trans=trans))


@pytest.mark.parametrize("key, value, message", [
    ("poses", np.zeros((30, 70)), "'poses' has shape"),
    ("joints", np.zeros((30, 23, 3)), "'joints' has shape"),
    ("trans", np.zeros((29, 3)), "'trans' has shape"),
    ("valid", np.ones(30), "'valid' has shape"),
    ("time", np.zeros(30), "'time' does not increase at frame 1"),
    ("gender", np.array("robot"), "gender 'robot'"),
    ("provenance", np.full(30, 7, np.int8), "'provenance'"),
    ("foot_contacts", None, "missing keys foot_contacts"),
    ("poses", None, "missing keys poses"),
])
def test_bad_npz_is_an_input_error_naming_file_and_key(tmp_path, key, value, message):
    with pytest.raises(InputError, match=message):
        load_motion(_write(tmp_path / "bad.npz", **{key: value}))


def test_not_an_npz_or_pickled_objects_are_input_errors(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    with pytest.raises(InputError, match="junk.npz"):
        load_motion(junk)
    obj = _write(tmp_path / "obj.npz", source=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError, match="obj.npz"):
        load_motion(obj)
    with pytest.raises(InputError, match="absent.npz"):
        load_motion(tmp_path / "absent.npz")


def test_motion_built_from_bad_arrays_is_a_usage_error():
    m = _motion()
    with pytest.raises(UsageError, match="poses"):
        Motion(poses=np.zeros((3, 10)), trans=m.trans[:3], joints=m.joints[:3], time=m.time[:3])


def test_smpl_to_smplh_to_smpl_is_exact_and_hand_rotation_lands_on_finger_roots():
    poses = _motion().poses
    h = smpl_to_smplh(poses)
    assert h.shape == (30, 156)
    np.testing.assert_array_equal(h[:, :66], poses[:, :66])
    np.testing.assert_allclose(smplh_to_smpl(h), poses, atol=1e-12)
    left_hand = poses[:, 66:69]
    for root in (0, 3, 6, 9, 12):  # index1, middle1, pinky1, ring1, thumb1 of the left hand
        np.testing.assert_allclose(h[:, 66 + 3 * root: 69 + 3 * root], left_hand, atol=1e-12)
    np.testing.assert_array_equal(h[:, 66 + 3: 66 + 6 + 3][:, 3:], 0.0)  # middle2 untouched


def test_smplh_to_smpl_takes_the_middle_finger_roots():
    h = np.random.default_rng(2).normal(size=(4, 156))
    s = smplh_to_smpl(h)
    np.testing.assert_array_equal(s[:, 66:69], h[:, 66 + 9: 66 + 12])  # left middle1 = hand joint 25
    np.testing.assert_array_equal(s[:, 69:72], h[:, 111 + 9: 111 + 12])  # right middle1 = joint 40
    m = _motion(dim=156)
    assert m.layout == "smplh" and m.smpl_poses.shape == (30, 72)
    assert m.with_layout("smpl").with_layout("smplh").poses.shape == (30, 156)


def test_resample_slerps_a_constant_rate_rotation_exactly_and_lerps_trans():
    t = np.arange(0, 61) / 60.0
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    rate = 2.0  # rad/s about one fixed axis: slerp between samples is exact
    poses = np.zeros((61, 72))
    poses[:, 0:3] = (rate * t)[:, None] * axis
    poses[:, 3 * 18: 3 * 18 + 3] = (-rate * t)[:, None] * axis
    trans = np.stack([t, 2 * t, -t], axis=1)
    contacts = np.zeros((61, 4), bool)
    contacts[30:] = True
    m = Motion(poses=poses, trans=trans, joints=np.zeros((61, 24, 3)), time=t, foot_contacts=contacts)
    r = m.resample(100.0)
    assert r.frame_count == 101 and r.mocap_framerate == 100.0
    np.testing.assert_allclose(r.time, np.arange(101) / 100.0, atol=1e-12)
    expected = Rotation.from_rotvec((rate * r.time)[:, None] * axis)
    got = Rotation.from_rotvec(r.poses[:, 0:3])
    assert np.max((expected.inv() * got).magnitude()) < 1e-9
    assert np.max((Rotation.from_rotvec((-rate * r.time)[:, None] * axis).inv()
                   * Rotation.from_rotvec(r.poses[:, 54:57])).magnitude()) < 1e-9
    np.testing.assert_allclose(r.trans, np.stack([r.time, 2 * r.time, -r.time], axis=1), atol=1e-12)
    # nearest: the contact starts at t = 0.5 s, so frames at 0.5 s onward are in contact
    np.testing.assert_array_equal(r.foot_contacts[:, 0], r.time >= 0.5 - 1e-9 - 1 / 120)
    with pytest.raises(UsageError):
        m.resample(0.0)


def test_contact_source_says_whether_the_flags_are_known_and_survives_the_npz(tmp_path):
    m = _motion()
    assert m.contact_source == "given" and m.contacts_known  # flags handed in without a source
    unknown = Motion(poses=m.poses, trans=m.trans, joints=m.joints, time=m.time)
    assert unknown.contact_source == "" and not unknown.contacts_known and not unknown.foot_contacts.any()
    save_motion(unknown, tmp_path / "u.npz")
    assert not load_motion(tmp_path / "u.npz").contacts_known
    from dataclasses import replace
    measured = replace(m, contact_source="mvnx")
    save_motion(measured, tmp_path / "m.npz")
    assert load_motion(tmp_path / "m.npz").contact_source == "mvnx"


def test_a_file_from_before_contact_source_treats_never_changing_flags_as_unknown(tmp_path):
    m = _motion()
    varying = _write(tmp_path / "varying.npz", contact_source=None)
    assert load_motion(varying).contact_source == "given"
    constant = _write(tmp_path / "constant.npz", contact_source=None, foot_contacts=np.ones((m.frame_count, 4), bool))
    assert load_motion(constant).contact_source == ""


def test_frames_takes_every_per_frame_array_at_the_indices_and_keeps_the_rest():
    m = _motion(t=10)
    m = Motion(m.poses, m.trans, m.joints, m.time, betas=m.betas + 1.0, foot_contacts=np.arange(40).reshape(10, 4) % 3 == 0,
               valid=np.arange(10) % 4 != 1, provenance=(np.arange(10) % 2).astype(np.int8),
               provenance_names=("measured", "interpolated"), source="take")
    for index, frames in ((slice(-3, None), [7, 8, 9]), (np.array([2, 4, 5]), [2, 4, 5])):
        part = m.frames(index)
        for name in ("poses", "trans", "joints", "time", "foot_contacts", "valid", "provenance"):
            np.testing.assert_array_equal(getattr(part, name), getattr(m, name)[frames], err_msg=name)
        np.testing.assert_array_equal(part.betas, m.betas)
        assert (part.provenance_names, part.source, part.mocap_framerate) == (m.provenance_names, "take", m.mocap_framerate)


def test_a_provenance_name_is_added_once_and_its_code_is_its_place():
    assert with_provenance_name(("measured",), "synthesized") == (("measured", "synthesized"), 1)
    assert with_provenance_name(("measured", "synthesized"), "synthesized") == (("measured", "synthesized"), 1)
    assert with_provenance_name(["synthesized", "measured"], "synthesized") == (("synthesized", "measured"), 0)
