"""SMPL fit sequences: the BEHAVE/COUCH folder layout, the flat npz, bad and malicious input."""
from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from body.fits import KinectFits
from body.skeleton import JOINT_INDEX, skeleton_from_height
from core.errors import InputError, UsageError
from ingest.smpl_fits import frame_time, load_fits, save_fit_npz


def write_fit(seq: Path, name: str, pose, trans, betas, fit: str = "fit02", extra=None) -> Path:
    folder = seq / name / "person" / fit
    folder.mkdir(parents=True, exist_ok=True)
    data = {"pose": np.asarray(pose, np.float32), "betas": np.asarray(betas, np.float32),
            "trans": np.asarray(trans, np.float32), **(extra or {})}
    file = folder / "person_fit.pkl"
    file.write_bytes(pickle.dumps(data, protocol=2))
    return file


def sequence(tmp_path: Path, names=("t0000.000", "t0000.500", "t0001.000"), dim=156) -> Path:
    seq = tmp_path / "Date01_Sub01_chair"
    for i, name in enumerate(names):
        pose = np.zeros(dim)
        pose[0] = 0.1 * i  # root rotation about x grows per frame
        write_fit(seq, name, pose, [0.1 * i, 0.0, 0.9], np.full(10, 0.5 + i), extra={"score": 0.9})
    return seq


def test_frame_time_parses_behave_folder_names():
    assert frame_time("t0003.033") == pytest.approx(3.033)
    assert frame_time("t0120.500") == pytest.approx(120.5)
    assert frame_time("t3.5") is None and frame_time("info.json") is None


def test_folder_layout_reads_pose_trans_betas_and_time_per_frame(tmp_path):
    seq = sequence(tmp_path)
    (seq / "info.json").write_text(json.dumps({"gender": "female", "cat": "chair"}))
    fits = load_fits(seq)
    assert np.allclose(fits.time, [0.0, 0.5, 1.0])
    assert fits.poses.shape == (3, 156) and np.allclose(fits.poses[:, 0], [0.0, 0.1, 0.2], atol=1e-6)
    assert np.allclose(fits.trans[:, 0], [0.0, 0.1, 0.2], atol=1e-6) and np.allclose(fits.trans[:, 2], 0.9)
    assert fits.betas.shape == (3, 10) and np.allclose(fits.shape_betas, 1.5)
    assert fits.valid.all() and fits.gender == "female"
    assert fits.source[1].endswith(os.path.join("t0000.500", "person", "fit02", "person_fit.pkl"))


def test_frame_without_the_fit_is_invalid_and_holds_the_nearest_valid_values(tmp_path):
    seq = sequence(tmp_path, names=("t0000.000", "t0000.500", "t0001.000", "t0001.500"))
    (seq / "t0001.000" / "person" / "fit02" / "person_fit.pkl").unlink()
    fits = load_fits(seq)
    assert fits.valid.tolist() == [True, True, False, True]
    assert fits.source[2] == ""
    assert np.all(np.isfinite(fits.poses))
    assert np.allclose(fits.poses[2], fits.poses[1]) or np.allclose(fits.poses[2], fits.poses[3])


def test_a_time_missing_from_the_frame_grid_becomes_an_invalid_frame(tmp_path):
    seq = sequence(tmp_path, names=("t0000.000", "t0000.500", "t0001.000", "t0002.000", "t0002.500"))
    fits = load_fits(seq)
    assert np.allclose(fits.time, [0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    assert fits.valid.tolist() == [True, True, True, False, True, True]


def test_the_highest_numbered_fit_is_read_unless_one_is_named(tmp_path):
    seq = sequence(tmp_path, names=("t0000.000", "t0001.000"))
    for name in ("t0000.000", "t0001.000"):
        write_fit(seq, name, np.zeros(156), [5.0, 0.0, 0.0], np.zeros(10), fit="fit01")
    assert np.allclose(load_fits(seq).trans[:, 0], [0.0, 0.1], atol=1e-6)  # fit02
    assert np.allclose(load_fits(seq, fit="fit01").trans[:, 0], 5.0)
    with pytest.raises(UsageError):
        load_fits(seq, fit="final")


def test_malicious_pickle_is_refused_naming_the_file_and_never_runs(tmp_path):
    seq = sequence(tmp_path)
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    bad = seq / "t0000.500" / "person" / "fit02" / "person_fit.pkl"
    bad.write_bytes(pickle.dumps({"pose": Evil(), "betas": [0.0], "trans": [0, 0, 0]}))
    with pytest.raises(InputError, match=r"t0000\.500.*refused pickle global"):
        load_fits(seq)
    assert not marker.exists()


@pytest.mark.parametrize("field, value, message", [
    ("pose", np.zeros(70), "pose has 70 values"),
    ("trans", np.zeros(2), "trans has 2 values"),
    ("betas", np.zeros((2, 3)), "betas has shape"),
    ("pose", np.full(72, np.nan), "non-finite"),
])
def test_fit_with_wrong_shape_or_nan_is_an_input_error_naming_the_frame(tmp_path, field, value, message):
    seq = sequence(tmp_path, dim=72)
    values = {"pose": np.zeros(72), "trans": np.zeros(3), "betas": np.zeros(10), field: value}
    write_fit(seq, "t0001.000", values["pose"], values["trans"], values["betas"])
    with pytest.raises(InputError, match=rf"t0001\.000.*{message}"):
        load_fits(seq)


def test_folder_without_frame_folders_is_an_input_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no frame folders"):
        load_fits(tmp_path / "empty")


# ---- flat npz -----------------------------------------------------------------------------------
def test_flat_npz_reads_poses_trans_betas_time_valid(tmp_path):
    path = tmp_path / "fits.npz"
    np.savez(path, poses=np.zeros((4, 72)), trans=np.ones((4, 3)), betas=np.arange(10.0),
             time=np.array([0.0, 0.1, 0.2, 0.3]), valid=np.array([1, 1, 0, 1], bool), gender=np.array("male"))
    fits = load_fits(path)
    assert fits.valid.tolist() == [True, True, False, True] and fits.gender == "male"
    assert fits.betas.shape == (4, 10) and np.allclose(fits.shape_betas, np.arange(10.0))
    assert fits.source[2] == "" and fits.source[0] == f"{path}#0"


def test_behave_smpl_fit_all_npz_with_frame_time_names_is_read(tmp_path):
    path = tmp_path / "smpl_fit_all.npz"
    np.savez(path, poses=np.zeros((2, 156)), trans=np.zeros((2, 3)), betas=np.zeros((2, 10)),
             frame_times=np.array(["t0003.000", "t0003.033"]), gender=np.array("female"))
    assert np.allclose(load_fits(path).time, [3.0, 3.033])


@pytest.mark.parametrize("change, message", [
    ({"poses": np.zeros((3, 70))}, "'poses' has shape"),
    ({"trans": np.zeros((2, 3))}, "'trans' has shape"),
    ({"time": np.array([0.0, 0.2, 0.1])}, "do not increase at frame 2"),
    ({"trans": np.array([[0, 0, 0], [0, np.inf, 0], [0, 0, 0]])}, "'trans' has a non-finite value at frame 1"),
    ({"valid": np.zeros(2, bool)}, "'valid' has shape"),
])
def test_bad_npz_is_an_input_error_naming_file_and_key(tmp_path, change, message):
    arrays = {"poses": np.zeros((3, 72)), "trans": np.zeros((3, 3)), "betas": np.zeros(10),
              "time": np.array([0.0, 0.1, 0.2]), **change}
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(InputError, match=rf"bad\.npz: .*{message}"):
        load_fits(path)


def test_npz_holding_pickled_objects_is_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, poses=np.array([{"a": 1}], dtype=object), trans=np.zeros((1, 3)), betas=np.zeros(10),
             time=np.zeros(1))
    with pytest.raises(InputError, match="obj.npz"):
        load_fits(path)


# ---- to_motion ----------------------------------------------------------------------------------
def test_to_motion_places_the_pelvis_at_trans_and_keeps_invalid_frames_marked(tmp_path):
    seq = sequence(tmp_path, names=("t0000.000", "t0000.500", "t0001.000", "t0001.500"))
    (seq / "t0001.000" / "person" / "fit02" / "person_fit.pkl").unlink()
    skeleton = skeleton_from_height(1.75)
    motion = load_fits(seq).to_motion(skeleton=skeleton)
    assert motion.layout == "smplh" and motion.frame_count == 4
    assert motion.valid.tolist() == [True, True, False, True]
    assert [motion.provenance_names[p] for p in motion.provenance] == ["measured", "measured", "missing", "measured"]
    # the height skeleton has no root offset: the pelvis joint is trans itself
    assert np.allclose(motion.joints[:, JOINT_INDEX["pelvis"]], motion.trans)
    # identity body pose with a root rotation of 0.1 rad about x (SMPL body x = left): the head stays
    # one neck-to-pelvis distance from the pelvis
    d = np.linalg.norm(motion.joints[:, JOINT_INDEX["head"]] - motion.joints[:, 0], axis=1)
    assert np.allclose(d, np.linalg.norm(skeleton.rest_joints()[JOINT_INDEX["head"]] - skeleton.rest_joints()[0]))


def test_kinect_fits_from_an_smpl_npz_round_trip_through_motion(tmp_path):
    path = tmp_path / "fits.npz"
    poses = np.random.default_rng(1).normal(scale=0.2, size=(5, 72))
    np.savez(path, poses=poses, trans=np.zeros((5, 3)), betas=np.zeros(10), time=np.arange(5) / 30.0)
    fits = load_fits(path)
    assert isinstance(fits, KinectFits)
    motion = fits.to_motion()
    assert np.allclose(motion.poses, poses) and motion.mocap_framerate == pytest.approx(30.0)


def test_saved_fit_npz_reads_back_with_its_invalid_frames_and_gender(tmp_path):
    rng = np.random.default_rng(4)
    t = 6
    valid = np.array([True, True, False, True, False, True])
    fits = KinectFits(time=np.arange(t) / 30.0, poses=rng.normal(0, 0.3, (t, 72)), trans=rng.normal(0, 1, (t, 3)),
                      betas=rng.normal(0, 1, (t, 10)), valid=valid, source=("",) * t, gender="female")
    save_fit_npz(fits, tmp_path / "fits.npz")
    back = load_fits(tmp_path / "fits.npz")
    for key in ("time", "poses", "trans", "betas", "valid"):
        np.testing.assert_array_equal(getattr(back, key), getattr(fits, key))
    assert back.gender == "female"
