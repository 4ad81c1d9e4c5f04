"""The published COUCH layout (ingest.couch_dataset) and its sequences in the chair frame
(jobs.dataset_couch), on a small tree of that layout written here from procedural interactions
seen by a tilted, y-down camera."""
from __future__ import annotations

import functools
import io
import json
import math
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from body.motion import Motion, smpl_to_smplh
from body.skeleton import JOINT_INDEX
from core.errors import InputError, UsageError
from fusion.align import RigidTransform
from ingest.chairs import save_chair_triangles
from ingest.couch_dataset import (
    list_couch_sequences,
    read_couch_sequence,
    read_couch_split,
    read_object_fits,
    sequences_dir,
)
from jobs.dataset import transform_motion
from jobs.dataset_couch import couch_sequences, find_up, floor_up, interaction_of, rotation_to_z
from sim.chairs import ChairParameters, chair_mesh
from sim.interactions import generate_interaction
from synth.chair import ChairMesh, estimate_chair_frame
from synth.features import FeatureExtractor, character_roots

FPS = 30.0


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


# Chair frame (z up) -> a Kinect colour camera's frame (x right, y down, z forward) looking along the
# chair frame's +x, then yawed, pitched 18 deg and rolled 6 deg: the camera is not level.
Y_DOWN = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
# The template's own coordinates, as a scan's: y up, turned and shifted from the chair frame.
TEMPLATE = RigidTransform(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) @ _rot(2, 30.0),
                          np.array([0.2, -0.1, 0.05]))


def camera(yaw_deg: float) -> RigidTransform:
    return RigidTransform(_rot(2, 6.0) @ _rot(0, -18.0) @ Y_DOWN @ _rot(2, yaw_deg), np.array([0.3, 0.9, 3.2]))


@dataclass(frozen=True)
class Spec:
    name: str
    kind: str
    seed: int
    chair: ChairParameters
    object_name: str
    object_folder: str  # the frame sub-folder of the object fits (BEHAVE: "chair" for every chair)
    mesh: str  # the template's path under objects/
    yaw_deg: float
    info: dict


@dataclass(frozen=True)
class Written:
    spec: Spec
    truth: Motion  # the written window, in the chair frame (chair_mesh's frame)
    hand_contacts: np.ndarray  # the generator's, on the window
    hand_targets: np.ndarray  # the generator's touched points on its contact frames, NaN elsewhere


ARMCHAIR = ChairParameters(armrests=True)
STOOL = ChairParameters(seat_width_m=0.40, seat_depth_m=0.40, back=False)
SPECS = (
    Spec("Date01_Sub01_chairwood_hand", "left_hand", 4, ARMCHAIR, "chairwood", "chair", "chairwood/chairwood_f2500.ply",
         40.0, {"cat": "chairwood", "gender": "male", "interaction": "free_interaction"}),
    Spec("Date02_Sub03_stool_sit", "no_contact", 3, STOOL, "stool", "stool", "stool.ply", 100.0,
         {"cat": "stool", "gender": "female"}),
)
TAIL_S = 2.0  # the written window ends this long after the last contact (or after sitting down)


def _window(it) -> np.ndarray:
    """Frames from the approach to TAIL_S after the last hand contact, or after sitting down."""
    if it.hand_contacts.any():
        end = int(np.flatnonzero(it.hand_contacts.any(axis=1))[-1])
    else:
        pelvis = it.motion.joints[:, JOINT_INDEX["pelvis"], 2]
        end = int(np.argmax(pelvis < pelvis.min() + 0.02))
    return np.arange(min(end + int(TAIL_S * FPS), it.motion.frame_count))


def _frame_name(t: float) -> str:
    ms = round(t * 1000.0)
    return f"t{ms // 1000:04d}.{ms % 1000:03d}"


def _pickle(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data, protocol=2))


@functools.cache
def _take(kind: str, seed: int, chair: ChairParameters):
    return generate_interaction(kind, seed, fps=FPS, chair=chair)


def write_sequence(root: Path, spec: Spec, rng: np.random.Generator, *, frames: np.ndarray | None = None,
                   nested: bool = True, drop_person=(), drop_object=(), outlier: int | None = None) -> Written:
    """One sequence folder (info.json, frame folders with the person's and the object's fits) and its
    template under root/objects, the fits in the frame of ``camera(spec.yaw_deg)``. ``frames``: the
    take's frames to write (default _window); ``nested``: under root/sequences (else root)."""
    it = _take(spec.kind, spec.seed, spec.chair)
    keep = _window(it) if frames is None else np.asarray(frames)
    truth = it.motion.at_times(it.motion.time[keep])
    cam = camera(spec.yaw_deg)
    seen = transform_motion(truth, cam)
    poses = smpl_to_smplh(seen.poses).astype(np.float32)
    folder = (root / "sequences" if nested else root) / spec.name
    folder.mkdir(parents=True)
    (folder / "info.json").write_text(json.dumps(spec.info))
    vertices, triangles = chair_mesh(spec.chair)
    mesh_path = root / "objects" / spec.mesh
    mesh_path.parent.mkdir(parents=True, exist_ok=True)
    template = TEMPLATE.apply(vertices)
    save_chair_triangles(template, triangles, mesh_path)
    centre = template.mean(axis=0)
    # x_cam = cam(x_chair) and x_chair = TEMPLATE^-1(v): the template's pose is cam after TEMPLATE^-1,
    # each fit turned about the template's centre by a little noise
    place = cam.compose(TEMPLATE.inverse())
    n = len(keep)
    noise = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.4, (n, 3)))).as_matrix()
    rotations = np.einsum("ij,njk->nik", place.rotation, noise)
    origins = place.apply(centre) + rng.normal(0.0, 0.004, (n, 3))
    if outlier is not None:  # one gross misfit
        rotations[outlier] = rotations[outlier] @ _rot(2, 35.0)
        origins[outlier] += [0.3, 0.0, 0.2]
    angles = Rotation.from_matrix(rotations).as_rotvec().astype(np.float32)
    origins = origins.astype(np.float32)
    for k, t in enumerate(truth.time):
        frame = folder / _frame_name(float(t))
        if k in drop_person:
            os.makedirs(frame / "person")
        else:
            _pickle(frame / "person" / "fit01" / "person_fit.pkl",
                    {"pose": poses[k], "betas": np.zeros(10, np.float32), "trans": seen.trans[k].astype(np.float32),
                     "score": 0.9})
        if k not in drop_object:
            _pickle(frame / spec.object_folder / "fit01" / f"{spec.object_folder}_fit.pkl",
                    {"angle": angles[k], "trans": origins[k]})
    return Written(spec, truth, it.hand_contacts[keep], it.hand_targets[keep])


def _truth_frame(spec: Spec) -> RigidTransform:
    """The generator's chair frame -> the chair frame the reader is to find. With a backrest,
    estimate_chair_frame on the generator's own mesh (z up, the floor at 0); a backless seat takes its
    facing from the sitter, who faces the generator's +x."""
    if not spec.chair.back:
        return RigidTransform.identity()
    return estimate_chair_frame(*chair_mesh(spec.chair))[0]


# ---- the dataset tree --------------------------------------------------------------------------------
DROP_PERSON, DROP_OBJECT, OUTLIER = (50, 51, 52), (7, 8), 20
ABSENT = "Date09_Sub09_absent"


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """The two SPECS sequences under DIR/sequences (fits missing here and there, one gross chair
    misfit) and a split.json that also names a sequence that is not there."""
    root = tmp_path_factory.mktemp("couch")
    rng = np.random.default_rng(0)
    written = [write_sequence(root, s, rng, drop_person=DROP_PERSON, drop_object=DROP_OBJECT, outlier=OUTLIER)
               for s in SPECS]
    (root / "split.json").write_text(json.dumps({"train": [SPECS[0].name, ABSENT], "test": [SPECS[1].name]}))
    return root, written


@pytest.fixture(scope="module")
def built(tree):
    root, written = tree
    log = io.StringIO()
    sequences, split = couch_sequences(root, log=log)
    return sequences, split, log.getvalue(), written


def _valid_error(seq, w: Written) -> np.ndarray:
    n = min(seq.motion.frame_count, w.truth.frame_count)
    truth = _truth_frame(w.spec).apply(w.truth.joints[:n])
    valid = seq.motion.valid[:n]
    return np.linalg.norm(seq.motion.joints[:n][valid] - truth[valid], axis=-1)


# ---- tests -------------------------------------------------------------------------------------------
def test_sequences_read_back_in_the_chair_frame_match_the_truth_within_a_centimetre(built):
    sequences, _, _, written = built
    assert [s.name for s in sequences] == [w.spec.name for w in written]
    for seq, w in zip(sequences, written):
        assert np.all(np.abs(np.diff(seq.motion.time) * FPS - 1.0) < 1e-6)
        assert abs(seq.motion.frame_count - w.truth.frame_count) <= 1  # millisecond frame names may drop the last
        assert not seq.motion.valid[list(DROP_PERSON)].any() and seq.motion.valid.sum() >= seq.motion.frame_count - 4
        err = _valid_error(seq, w)
        assert err.max() < 0.01, f"{seq.name}: joints {err.max() * 100:.2f} cm from the truth"
        # the mesh went the same way
        truth_mesh = _truth_frame(w.spec).apply(chair_mesh(w.spec.chair)[0])
        assert np.abs(seq.chair_vertices - truth_mesh).max() < 0.01
        np.testing.assert_array_equal(seq.chair_triangles, chair_mesh(w.spec.chair)[1])


def test_the_seated_pelvis_sits_over_the_seat_at_its_height_facing_forward(built):
    sequences, _, _, written = built
    for seq, w in zip(sequences, written):
        n = min(seq.motion.frame_count, w.truth.frame_count)
        pelvis = w.truth.joints[:n, JOINT_INDEX["pelvis"]]
        seated = (pelvis[:, 2] < pelvis[:, 2].min() + 0.02) & seq.motion.valid[:n]
        assert seated.sum() >= 10
        assert abs(seq.meta["chair_frame"]["seat_height_m"] - w.spec.chair.seat_height_m) < 0.005
        over_seat = seq.motion.joints[:n][seated, JOINT_INDEX["pelvis"], 2] - seq.meta["chair_frame"]["seat_height_m"]
        truth_over = pelvis[seated, 2] - w.spec.chair.seat_height_m
        np.testing.assert_allclose(over_seat, truth_over, atol=0.01)
        assert np.all(np.abs(seq.motion.joints[:n][seated, JOINT_INDEX["pelvis"], :2]).max() < 0.25)  # on the seat
        forward = character_roots(seq.motion.joints[:n][seated])[1]
        assert forward[:, 0].mean() > math.cos(math.radians(5.0)), f"{seq.name} faces {forward.mean(axis=0)}"


def test_up_is_the_floor_under_the_feet_though_the_camera_is_tilted_and_y_down(built):
    sequences, _, _, written = built
    for seq, w in zip(sequences, written):
        true_up = camera(w.spec.yaw_deg).rotation[:, 2]
        assert true_up[1] < -0.9  # the camera's y points down, roughly
        assert seq.meta["up"]["method"] == "feet (floor plane)"
        assert math.degrees(math.acos(min(1.0, float(np.dot(seq.meta["up"]["camera_up"], true_up))))) < 0.2
        assert 0.02 < seq.meta["feet_floor_m"] < 0.06  # the foot joints stand a few cm above the floor


def test_hand_contacts_are_found_where_the_generator_put_them(built):
    sequences, _, _, written = built
    for seq, w in zip(sequences, written):
        n = min(seq.motion.frame_count, w.truth.frame_count)
        truth_chair = ChairMesh(*chair_mesh(w.spec.chair))
        for k, hand in enumerate(("right_hand", "left_hand")):
            put = w.hand_contacts[:n, k] & seq.motion.valid[:n]
            found = seq.hand_contacts[:n, k]
            assert found[put].all(), f"{seq.name} {hand}: {int((put & ~found).sum())} generated contact frames missed"
            # every frame found has the true hand at the chair (within the labels' 5 cm, 5 mm of slack)
            near = truth_chair.distance(w.truth.joints[:n][found & seq.motion.valid[:n], JOINT_INDEX[hand]])
            assert np.all(near < 0.055)
            assert np.all(np.isfinite(seq.hand_targets[found, k]))
            if put.any():  # the contact's point is where the generator touched
                touched = _truth_frame(w.spec).apply(w.hand_targets[:n][put, k])
                gap = np.linalg.norm(seq.hand_targets[:n][put, k] - touched, axis=-1)
                assert gap.max() < 0.03, f"{seq.name} {hand}: target {gap.max() * 100:.1f} cm from the touch"
    assert sequences[0].hand_contacts[:, 1].any() and not sequences[1].hand_contacts.any()


def test_the_interaction_type_comes_from_info_json_or_else_from_the_hands(built):
    sequences, _, _, _ = built
    assert sequences[0].interaction == "free_interaction"
    assert sequences[0].meta["interaction_from"] == "info.json 'interaction'"
    assert sequences[1].interaction == "no_contact" and sequences[1].meta["interaction_from"] == "hand contacts"
    contacts = np.zeros((10, 2), bool)
    assert interaction_of({}, contacts) == ("no_contact", "hand contacts")
    contacts[3:6, 0] = True
    assert interaction_of({"cat": "x"}, contacts)[0] == "right_hand"
    contacts[4:8, 1] = True
    assert interaction_of({}, contacts)[0] == "both_hands"
    left = np.zeros((10, 2), bool)
    left[2:5, 1] = True
    assert interaction_of({}, left)[0] == "left_hand"
    kind, how = interaction_of({"interaction_type": "sit_and_wave"}, contacts)
    assert kind == "both_hands" and "'sit_and_wave' is not one of" in how


def test_the_meta_says_where_each_sequence_came_from(built):
    sequences, _, log, _ = built
    first, second = (s.meta for s in sequences)
    assert first["object"] == "chairwood" and first["object_folder"] == "chair"  # BEHAVE files chairs under "chair"
    assert first["mesh"].endswith("chairwood_f2500.ply") and second["mesh"].endswith("stool.ply")
    assert second["object_folder"] == "stool"
    assert first["fit_run"] == first["object_fit_run"] == "fit01"
    assert abs(first["fit_fps"] - FPS) < 0.05 and first["fps"] == FPS
    assert first["chair_fit_frames"] == first["kinect_frames"] - len(DROP_OBJECT)
    assert first["chair_pose"]["inliers"] < first["chair_fit_frames"]  # the gross misfit left out
    assert first["chair_frame"]["facing"] == "from backrest"
    assert second["chair_frame"]["facing"].startswith("from the seated person")  # a backless, square stool
    assert first["source"].endswith(str(Path("sequences") / SPECS[0].name)) and first["gender"] == "male"
    json.dumps(first)  # plain JSON
    assert f"{SPECS[0].name}: " in log and "up feet (floor plane)" in log


def test_split_json_is_kept_for_the_sequences_present(built, tree):
    _, split, log, _ = built
    assert split == {"train": [SPECS[0].name], "test": [SPECS[1].name]}
    assert ABSENT in log
    root, _ = tree
    assert read_couch_split(root, [SPECS[1].name]) == ({"train": [], "test": [SPECS[1].name]}, sorted([ABSENT, SPECS[0].name]))


@pytest.mark.parametrize("content, message", [
    ('{"train": ["a"], "test": ["a"]}', "in both train and test"),
    ('{"train": ["a"]}', "a split is an object"),
    ('{"train": "a", "test": []}', "train must be a list"),
    ("[1, 2", "not readable JSON"),
])
def test_a_malformed_split_json_is_an_error_naming_it(tmp_path, content, message):
    (tmp_path / "split.json").write_text(content)
    with pytest.raises(InputError, match=message) as error:
        read_couch_split(tmp_path, ["a"])
    assert str(tmp_path / "split.json") in str(error.value)


def test_the_features_of_a_couch_sequence_come_out_finite(built):
    sequences, _, _, _ = built
    seq = sequences[0]
    chair = ChairMesh(seq.chair_vertices, seq.chair_triangles, name=seq.name)
    f = FeatureExtractor(chair).features(seq.motion, hand_contacts=seq.hand_contacts, hand_targets=seq.hand_targets)
    assert f.frame_count == seq.motion.frame_count
    assert np.all(np.isfinite(f.posenet_input()[f.valid])) and np.all(np.isfinite(f.controlnet[f.valid]))
    assert f.valid.sum() > 0.9 * f.frame_count


# ---- a small tree beside the big one: layouts and bad input ------------------------------------------
def _seated(spec: Spec, count: int) -> np.ndarray:
    """``count`` frames of a take while its sitter sits still (the feet do not move)."""
    pelvis = _take(spec.kind, spec.seed, spec.chair).motion.joints[:, JOINT_INDEX["pelvis"], 2]
    start = int(np.argmax(pelvis < pelvis.min() + 0.02)) + 10
    return np.arange(start, start + count)


def _small(tmp_path: Path, frames: int = 12, **kwargs) -> tuple[Path, Written]:
    """SPECS[1] seated for ``frames`` frames, directly under DIR (no sequences/ folder, no split.json)."""
    w = write_sequence(tmp_path, SPECS[1], np.random.default_rng(1), frames=_seated(SPECS[1], frames),
                       nested=False, **kwargs)
    return tmp_path, w


def test_sequences_directly_under_dir_without_a_split_and_with_still_feet(tmp_path):
    root, w = _small(tmp_path, frames=45)
    (root / "calibs" / "Date02").mkdir(parents=True)  # beside the sequences, never one
    assert sequences_dir(root) == root and list_couch_sequences(root) == [SPECS[1].name]
    log = io.StringIO()
    sequences, split = couch_sequences(root, log=log)
    assert split is None and len(sequences) == 1
    up = sequences[0].meta["up"]
    # seated, the feet stand still: no floor plane, so up comes from the body, and it says so
    assert up["method"] == "body (pelvis to neck)" and up["fallback"].startswith("feet: the feet span")
    assert "up from the body, not the feet" in log.getvalue()
    given, _ = couch_sequences(root, up=camera(SPECS[1].yaw_deg).rotation[:, 2])
    assert given[0].meta["up"]["method"] == "given" and _valid_error(given[0], w).max() < 0.01


def test_the_template_is_centred_on_its_vertex_mean_unless_told_not_to(tmp_path):
    root, _ = _small(tmp_path)
    mean = read_couch_sequence(root, SPECS[1].name)
    none = read_couch_sequence(root, SPECS[1].name, centre="none")
    template = TEMPLATE.apply(chair_mesh(SPECS[1].chair)[0])
    np.testing.assert_allclose(mean.template_centre, template.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(mean.vertices, template - template.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(none.vertices, template, atol=1e-6)
    assert mean.chair_poses.valid.all() and mean.fits.valid.all()


def test_a_folder_without_sequences_is_an_error_naming_it(tmp_path):
    (tmp_path / "objects").mkdir()
    with pytest.raises(InputError, match="no COUCH sequence folders") as error:
        couch_sequences(tmp_path)
    assert str(tmp_path) in str(error.value)
    with pytest.raises(InputError, match="no such COUCH dataset folder"):
        couch_sequences(tmp_path / "absent")


def test_a_missing_object_mesh_is_an_error_naming_the_file_expected(tmp_path):
    root, _ = _small(tmp_path)
    (root / "objects" / "stool.ply").unlink()
    with pytest.raises(InputError, match="no such chair mesh") as error:
        couch_sequences(root)
    assert str(root / "objects" / "stool.ply") in str(error.value)


def test_a_sequence_without_any_person_fit_or_object_fit_is_an_error_naming_it(tmp_path):
    root, _ = _small(tmp_path)
    folder = root / SPECS[1].name
    for f in folder.glob("t*/stool/fit01/stool_fit.pkl"):
        f.unlink()
    with pytest.raises(InputError, match="no frame has the object's fit") as error:
        read_object_fits(folder, "stool")
    assert str(folder) in str(error.value)
    for f in folder.glob("t*/person/fit01/person_fit.pkl"):
        f.unlink()
    with pytest.raises(InputError, match="no frame has (a )?person/fit") as error:
        couch_sequences(root)
    assert str(folder) in str(error.value)


def test_a_corrupt_or_malicious_pickle_is_an_error_naming_it(tmp_path):
    root, _ = _small(tmp_path)
    frame = sorted((root / SPECS[1].name).glob("t*"))[3]
    person = frame / "person" / "fit01" / "person_fit.pkl"
    person.write_bytes(person.read_bytes()[:40])  # truncated
    with pytest.raises(InputError, match="not a readable model pickle") as error:
        couch_sequences(root)
    assert str(person) in str(error.value)
    person.unlink()
    chair = frame / "stool" / "fit01" / "stool_fit.pkl"
    chair.write_bytes(pickle.dumps({"angle": np.zeros(3), "trans": Path("/")}))  # names a global: refused
    with pytest.raises(InputError, match="refused pickle global") as error:
        couch_sequences(root)
    assert str(chair) in str(error.value)
    chair.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(InputError, match="not a dict of angle and trans"):
        couch_sequences(root)


@pytest.mark.parametrize("part, key", [("person", "trans"), ("stool", "trans"), ("stool", "angle")])
def test_a_nan_in_a_fit_is_an_error_naming_the_file(tmp_path, part, key):
    root, _ = _small(tmp_path)
    frame = sorted((root / SPECS[1].name).glob("t*"))[5]
    file = frame / part / "fit01" / f"{'person' if part == 'person' else part}_fit.pkl"
    data = pickle.loads(file.read_bytes())
    data[key] = np.array([0.0, np.nan, 1.0], np.float32)
    file.write_bytes(pickle.dumps(data))
    with pytest.raises(InputError, match=f"{key} has a non-finite value at index 1") as error:
        couch_sequences(root)
    assert str(file) in str(error.value)


def test_an_info_json_without_the_object_name_is_an_error_naming_it(tmp_path):
    root, _ = _small(tmp_path)
    info = root / SPECS[1].name / "info.json"
    info.write_text(json.dumps({"gender": "female"}))
    with pytest.raises(InputError, match="'cat' must name the object") as error:
        couch_sequences(root)
    assert str(info) in str(error.value)
    info.unlink()
    with pytest.raises(InputError, match="info.json: no such file"):
        couch_sequences(root)


def test_a_chair_that_moves_and_fits_sparser_than_a_motion_are_errors(tmp_path):
    root, _ = _small(tmp_path)
    for file in sorted((root / SPECS[1].name).glob("t*/stool/fit01/stool_fit.pkl"))[6:]:
        data = pickle.loads(file.read_bytes())
        data["trans"] = data["trans"] + np.float32(0.5)  # pushed half a metre away half-way through
        file.write_bytes(pickle.dumps(data))
    with pytest.raises(InputError, match="the chair moves") as error:
        couch_sequences(root)
    assert str(root / SPECS[1].name) in str(error.value)
    sparse = tmp_path / "sparse"
    take = _seated(SPECS[1], 150)
    write_sequence(sparse, SPECS[1], np.random.default_rng(2), frames=take[::30], nested=False)  # 1 fps
    with pytest.raises(InputError, match="at 1 fps; a motion needs fits at 10 fps"):
        couch_sequences(sparse)


# ---- the pieces ----------------------------------------------------------------------------------------
def test_rotation_to_z_takes_any_direction_to_up():
    for u in ([0.0, -1.0, 0.0], [0.1, -0.9, 0.3], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 1e-13, 0.0]):
        u = np.array(u) / np.linalg.norm(u)
        r = rotation_to_z(u)
        np.testing.assert_allclose(r @ u, [0.0, 0.0, 1.0], atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_the_floor_plane_needs_feet_that_span_it():
    rng = np.random.default_rng(3)
    joints = np.zeros((200, 24, 3))
    joints[:, JOINT_INDEX["neck"], 2] = 0.6
    tilt = _rot(0, 12.0)
    spread = np.stack([rng.uniform(-1, 1, 200), rng.uniform(-0.4, 0.4, 200), np.zeros(200)], axis=1)
    joints[:, JOINT_INDEX["left_foot"]] = spread
    joints[:, JOINT_INDEX["right_foot"]] = spread + [0.0, 0.0, 0.15]  # the swinging foot, higher
    joints = joints @ tilt.T
    up, info = floor_up(joints, tilt @ [0.0, 0.0, 1.0] + [0.05, 0.0, 0.0])
    np.testing.assert_allclose(up, tilt @ [0.0, 0.0, 1.0], atol=1e-9)
    line = joints.copy()
    line[:, JOINT_INDEX["left_foot"]] = (spread * [1.0, 0.0, 0.0]) @ tilt.T
    none, info = floor_up(line, tilt @ [0.0, 0.0, 1.0])
    assert none is None and "a line, not a plane" in info["reason"]
    motion_like = type("M", (), {"joints": joints, "valid": np.ones(200, bool)})
    with pytest.raises(UsageError, match="up must be one of feet, body"):
        find_up(motion_like, "sideways")


def test_dataset_build_from_couch_writes_features_with_the_dataset_split_through_the_cli(tree, tmp_path):
    import cli

    root, _ = tree
    out = tmp_path / "features"
    assert cli.main(["dataset", "build", "--from", f"couch:{root}", "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"] == f"couch {root}"
    assert manifest["split"]["train"] == [SPECS[0].name] and manifest["split"]["test"] == [SPECS[1].name]
    assert sorted(r["name"] for r in manifest["sequences"]) == sorted(s.name for s in SPECS)
    with np.load(out / f"{SPECS[0].name}.npz") as f:
        assert all(np.isfinite(f[b]).all() for b in ("J", "T", "G", "E", "I", "C", "controlnet"))
