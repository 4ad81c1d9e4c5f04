"""`dataset build --from motiondata:DIR` (jobs/dataset_motiondata.py) on the MotionData format fixture.

The fixture (../shared/data/formats/README.md): 24 frames at 30 Hz of a figure sitting down, facing
+z in Unity (our +x), the pelvis from 0.95 m to 0.58 m, arms out; its contact sensors hold no
contact. Variants (sensor contacts, a walk, 60 Hz, two Sequences) are made here by editing its type
trees with UnityPy. The expectations do not come from the code under test: the pelvis is read from
the clip with UnityPy and converted by the axis change written out by hand (our x = Unity z,
y = -Unity x, z = Unity y), and the test chair is built here in a known chair frame, placed in the
clip's world at a known yaw and origin, and written in Unity coordinates.
"""
from __future__ import annotations

import copy
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from body.skeleton import JOINT_INDEX
from core.errors import InputError
from synth.chair import ChairMesh, box_mesh, merge_meshes

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT.parent / "shared" / "data" / "formats" / "motiondata_fixture.asset"
MOTIONDATA_ID = 11400000  # the MotionData object's path id in the fixture
FRAMES = 24
RIGHT_RUNS = ((2, 6), (14, 20))  # the edited right-wrist sensor's contact runs (frame positions, stop exclusive)
# The test chair, in its own chair frame (x forward, y left, z up; origin on the floor under the seat
# centre): a seat, four legs, a tall backrest behind, and a side panel by the right hand, whose arm the
# fixture holds out at y = -0.69 m. The panel stays lower than the backrest, which sets the facing.
SEAT_TOP_M = 0.48
PANEL_FACE_Y_M = -0.77
CHAIR_PARTS = (
    ((-0.22, -0.23, 0.43), (0.22, 0.23, SEAT_TOP_M)),  # seat
    ((-0.26, -0.23, 0.43), (-0.22, 0.23, 1.40)),  # backrest, behind the seat
    ((-0.22, -0.23, 0.0), (-0.18, -0.19, 0.43)), ((-0.22, 0.19, 0.0), (-0.18, 0.23, 0.43)),  # legs
    ((0.18, -0.23, 0.0), (0.22, -0.19, 0.43)), ((0.18, 0.19, 0.0), (0.22, 0.23, 0.43)),
    ((-0.20, -0.80, 0.0), (0.05, PANEL_FACE_Y_M, 1.30)),  # side panel
)
PANEL = CHAIR_PARTS[-1]
YAW_DEG = 10.0  # the chair in the clip's world (z up): turned by this about z ...
ORIGIN = np.array([-0.40, 0.05, 0.0])  # ... and standing here, under the fixture's seated pelvis


def _rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _chair_in_chair_frame() -> tuple[np.ndarray, np.ndarray]:
    return merge_meshes([box_mesh(lo, hi) for lo, hi in CHAIR_PARTS])


def _world_to_unity(points: np.ndarray) -> np.ndarray:
    """Ours (x forward, y left, z up) -> Unity (x right, y up, z forward), written out by hand."""
    return np.stack([-points[:, 1], points[:, 2], points[:, 0]], axis=1)


def _write_unity_chair(path: Path) -> None:
    """The test chair placed in the clip's world, in Unity coordinates; the winding reversed, as a
    mirror image's must be for its faces to keep pointing outward."""
    from ingest.chairs import save_chair_triangles

    vertices, triangles = _chair_in_chair_frame()
    world = vertices @ _rz(YAW_DEG).T + ORIGIN
    save_chair_triangles(_world_to_unity(world), triangles[:, ::-1], path)


def _signed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Positive for a closed mesh whose triangles run counter-clockwise seen from outside."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _parts_volume() -> float:
    return float(sum(np.prod(np.subtract(hi, lo)) for lo, hi in CHAIR_PARTS))


def _box_distance(points: np.ndarray, lo, hi) -> np.ndarray:
    """Distance of each point from an axis-aligned box (0 inside)."""
    return np.linalg.norm(np.maximum(np.maximum(np.subtract(lo, points), np.subtract(points, hi)), 0.0), axis=-1)


def _unity_pelvis(path: Path) -> np.ndarray:
    """(T, 3) the clip's pelvis bone in our frame, read with UnityPy directly."""
    import UnityPy

    env = UnityPy.load(str(path))
    data = next(o for o in env.objects if o.path_id == MOTIONDATA_ID).read_typetree()
    bone = [b["Name"] for b in data["Source"]["Bones"]].index("pelvis")
    unity = np.array([[f["World"][bone][k] for k in ("e03", "e13", "e23")] for f in data["Frames"]])
    return np.stack([unity[:, 2], -unity[:, 0], unity[:, 1]], axis=1)


def _needs_fixture() -> None:
    if not FIXTURE.is_file():
        pytest.skip(f"the MotionData fixture is not at {FIXTURE} (the ../shared folder beside the project is absent)")
    pytest.importorskip("UnityPy", reason="UnityPy is the unity extra (make test installs it)")


# ---- the clips and folders ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> dict[str, Path]:
    """Edited copies of the fixture, by name (module docstring), from one UnityPy load."""
    _needs_fixture()
    import UnityPy

    env = UnityPy.load(str(FIXTURE))
    objects = {o.path_id: o for o in env.objects}
    original = {pid: o.read_typetree() for pid, o in objects.items()}
    names = [b["Name"] for b in original[MOTIONDATA_ID]["Source"]["Bones"]]
    folder = tmp_path_factory.mktemp("clips")
    right = np.zeros(FRAMES)
    for a, b in RIGHT_RUNS:
        right[a:b] = 1.0

    def sensors(trees):
        return next(t for t in trees.values() if "Sensors" in t)

    def contacts(trees):
        for sensor in sensors(trees)["Sensors"]:
            if names[sensor["Bone"]] in ("right_wrist", "left_wrist"):
                sensor["RegularContacts"] = list(right) if names[sensor["Bone"]] == "right_wrist" else [0.0] * FRAMES

    def no_wrists(trees):
        module = sensors(trees)
        module["Sensors"] = [s for s in module["Sensors"] if names[s["Bone"]] not in ("right_wrist", "left_wrist")]

    def walk(trees):  # the first frame's standing T-pose carried along Unity z (our +x) at 1.2 m/s
        frames = trees[MOTIONDATA_ID]["Frames"]
        for k, frame in enumerate(frames):
            frame["World"] = copy.deepcopy(frames[0]["World"])
            for matrix in frame["World"]:
                matrix["e23"] += 0.04 * k

    def hz60(trees):
        contacts(trees)
        trees[MOTIONDATA_ID]["Framerate"] = 60.0
        for frame in trees[MOTIONDATA_ID]["Frames"]:
            frame["Timestamp"] = (frame["Index"] - 1) / 60.0

    def two(trees):
        trees[MOTIONDATA_ID]["Sequences"] = [{"Start": 1, "End": 24}, {"Start": 1, "End": 12}]

    out = {"fixture": FIXTURE}
    for name, edit in (("contacts", contacts), ("no_wrists", no_wrists), ("walk", walk), ("hz60", hz60),
                       ("two", two)):
        trees = copy.deepcopy(original)
        edit(trees)
        for pid, obj in objects.items():
            obj.save_typetree(trees[pid])
        out[name] = folder / f"{name}.asset"
        out[name].write_bytes(env.file.save())
    return out


def _by_name(sequences) -> dict:
    return {s.name: s for s in sequences}


@pytest.fixture(scope="module")
def stool_dir(clips, tmp_path_factory):
    """No meshes: the fixture at the top, the sensor-contact clip in a sub-folder, and a split.json."""
    from jobs.dataset_motiondata import motiondata_sequences

    root = tmp_path_factory.mktemp("stools")
    shutil.copy(clips["fixture"], root / "motiondata_fixture.asset")
    (root / "sub").mkdir()
    shutil.copy(clips["contacts"], root / "sub" / "contacts.asset")
    (root / "split.json").write_text(json.dumps({"train": ["motiondata_fixture"], "test": ["contacts"]}))
    sequences, split = motiondata_sequences(root)
    return _by_name(sequences), split


@pytest.fixture(scope="module")
def mesh_dir(clips, tmp_path_factory):
    """Each clip with the test chair beside it in Unity coordinates (.obj and .ply)."""
    from jobs.dataset_motiondata import motiondata_sequences

    root = tmp_path_factory.mktemp("meshes")
    for name, suffix in (("fixture", ".obj"), ("contacts", ".ply"), ("no_wrists", ".obj")):
        shutil.copy(clips[name], root / f"{name}.asset")
        _write_unity_chair(root / f"{name}{suffix}")
    sequences, split = motiondata_sequences(root)
    return _by_name(sequences), split


@pytest.fixture(scope="module")
def other_dir(clips, tmp_path_factory):
    """A walk, a 60 Hz clip and a clip of two Sequences; no meshes, no split.json."""
    from jobs.dataset_motiondata import motiondata_sequences

    root = tmp_path_factory.mktemp("others")
    for name in ("walk", "hz60", "two"):
        shutil.copy(clips[name], root / f"{name}.asset")
    sequences, split = motiondata_sequences(root)
    return _by_name(sequences), split


# ---- pure parts ------------------------------------------------------------------------------------
def test_a_z_up_box_written_in_unity_coordinates_comes_back_in_place_with_outward_normals():
    from jobs.dataset_motiondata import unity_mesh_to_world

    lo, hi = np.array([0.3, -1.2, 0.1]), np.array([0.9, -0.4, 0.5])
    vertices, triangles = box_mesh(lo, hi)
    assert _signed_volume(vertices, triangles) == pytest.approx(0.6 * 0.8 * 0.4)
    back, back_triangles = unity_mesh_to_world(_world_to_unity(vertices), triangles[:, ::-1])
    np.testing.assert_allclose(back, vertices, atol=1e-12)
    assert _signed_volume(back, back_triangles) == pytest.approx(0.6 * 0.8 * 0.4)  # outward again
    np.testing.assert_array_equal(back_triangles, triangles)


def test_run_targets_carry_the_next_runs_point_before_it_and_nan_after_the_last():
    from jobs.dataset_motiondata import run_targets

    flags = np.array([0, 0, 1, 1, 0, 1, 0, 0], bool)
    a, b = np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0])
    out = run_targets(flags, [a, b])
    np.testing.assert_array_equal(out[:4], np.tile(a, (4, 1)))
    np.testing.assert_array_equal(out[4:6], np.tile(b, (2, 1)))
    assert np.isnan(out[6:]).all()
    assert np.isnan(run_targets(np.zeros(3, bool), [])).all()


def test_sequence_names_are_safe_folder_names_with_the_sequence_when_a_clip_has_several():
    from jobs.dataset_motiondata import sequence_name

    assert sequence_name("Sit Chair 01") == "Sit_Chair_01"
    assert sequence_name(".hidden") == "_.hidden"
    assert sequence_name("take", 1, 3) == "take_seq1"


def test_split_json_names_clips_and_gives_every_sequence_of_each_and_bad_splits_are_refused(tmp_path):
    from jobs.dataset_motiondata import read_clip_split

    names_of = {"a": ["a_seq0", "a_seq1"], "b": ["b"], "c": ["c"]}
    assert read_clip_split(tmp_path, names_of) is None
    path = tmp_path / "split.json"
    path.write_text(json.dumps({"train": ["a"], "test": ["b"]}))
    assert read_clip_split(tmp_path, names_of) == {"train": ["a_seq0", "a_seq1"], "test": ["b"]}
    for split, match in (({"train": ["a"], "test": ["zz"]}, "names zz, which"),
                         ({"train": ["a"], "test": ["a"]}, "a in both train and test"),
                         ({"train": ["a"]}, "exactly the lists train and test")):
        path.write_text(json.dumps(split))
        with pytest.raises(InputError, match=match):
            read_clip_split(tmp_path, names_of)
    path.write_text("{not json")
    with pytest.raises(InputError, match="split.json: not readable JSON"):
        read_clip_split(tmp_path, names_of)


def test_a_folder_without_clips_two_clips_of_one_stem_or_two_meshes_beside_one_are_refused(tmp_path):
    from jobs.dataset_motiondata import find_clips, mesh_beside, motiondata_sequences

    with pytest.raises(InputError, match="no MotionData clips"):
        motiondata_sequences(tmp_path)
    with pytest.raises(InputError, match="no such folder"):
        motiondata_sequences(tmp_path / "absent")
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "take.asset").write_bytes(b"x")
    with pytest.raises(InputError, match="two clips named 'take'"):
        find_clips(tmp_path)
    clip = tmp_path / "a" / "take.asset"
    (tmp_path / "a" / "take.obj").write_text("")
    (tmp_path / "a" / "take.ply").write_text("")
    with pytest.raises(InputError, match="two chair meshes beside it"):
        mesh_beside(clip)


# ---- from the fixture --------------------------------------------------------------------------------
def test_a_broken_clip_is_an_input_error_naming_it(clips, tmp_path):
    from jobs.dataset_motiondata import motiondata_sequences

    shutil.copy(clips["fixture"], tmp_path / "motiondata_fixture.asset")
    (tmp_path / "a_broken.asset").write_bytes(b"this is no unity file " * 20)
    with pytest.raises(InputError, match=r"a_broken\.asset: UnityPy cannot read it"):
        motiondata_sequences(tmp_path)


def test_a_mesh_in_its_own_coordinates_far_from_the_seated_pelvis_is_refused_naming_it(clips, tmp_path):
    from ingest.chairs import save_chair_triangles
    from jobs.dataset_motiondata import motiondata_sequences

    shutil.copy(clips["fixture"], tmp_path / "far.asset")
    vertices, triangles = _chair_in_chair_frame()
    save_chair_triangles(_world_to_unity(vertices + [2.0, 1.0, 0.0]), triangles[:, ::-1], tmp_path / "far.obj")
    with pytest.raises(InputError, match=r"far\.obj: the seated pelvis is \d\.\d\d m outside the chair's footprint"):
        motiondata_sequences(tmp_path)


def test_without_a_mesh_a_stool_stands_under_the_seated_pelvis_in_the_chair_frame_facing_plus_x(stool_dir):
    from jobs.dataset import seated_frames
    from synth.features import character_roots

    seq = stool_dir[0]["motiondata_fixture"]
    m = seq.motion
    assert m.frame_count == FRAMES and np.allclose(np.diff(m.time), 1 / 30)
    assert seq.interaction == "no_contact" and seq.meta["seated_from"] == "pelvis low and still"
    assert seq.meta["chair"]["generator"] == "sim.chairs" and "stool under the median seated pelvis" in \
        seq.meta["chair"]["placement"]
    assert seq.meta["clip"] == "motiondata_fixture.asset" and seq.meta["motiondata"]["styles"] == \
        {"Idle": 9, "Walk": 7, "Sit": 8}
    seated = seated_frames(m)
    assert seated.sum() >= 2 and seated[-1]  # the last frames, the pelvis lowest and slowest
    seat_top = seq.chair_vertices[:, 2].max()
    above = m.joints[seated, 0, 2] - seat_top
    assert np.all((above > 0.05) & (above < 0.15))  # the pelvis ~9 cm above the seat
    lo, hi = seq.chair_vertices[:, :2].min(axis=0), seq.chair_vertices[:, :2].max(axis=0)
    np.testing.assert_allclose(lo, -hi, atol=1e-9)  # the stool centred on the chair frame's origin
    assert np.all(np.abs(m.joints[seated, 0, :2]) < 0.01)  # ... right under the seated pelvis
    _, forward = character_roots(m.joints[seated])
    assert np.all(forward[:, 0] > 0.999)  # facing +x
    # the clip in the chair frame: the world pelvis (read by hand) shifted to the seated pelvis
    world = _unity_pelvis(FIXTURE)
    shift = np.median(world[seated, :2], axis=0)
    np.testing.assert_allclose(m.joints[:, 0], world - [shift[0], shift[1], 0.0], atol=1e-4)
    assert not seq.hand_contacts.any() and np.isnan(seq.hand_targets).all()  # the sensors say no contact
    assert seq.meta["hand_contacts"]["right"]["source"] == "contact sensor on right_wrist"


def test_hand_contacts_come_from_the_wrist_sensors_with_the_run_means_as_targets(stool_dir):
    seq = stool_dir[0]["contacts"]
    expected = np.zeros(FRAMES, bool)
    for a, b in RIGHT_RUNS:
        expected[a:b] = True
    np.testing.assert_array_equal(seq.hand_contacts[:, 0], expected)
    assert not seq.hand_contacts[:, 1].any() and np.isnan(seq.hand_targets[:, 1]).all()
    wrist = seq.motion.joints[:, JOINT_INDEX["right_wrist"]]
    (a1, b1), (a2, b2) = RIGHT_RUNS
    first, second = wrist[a1:b1].mean(axis=0), wrist[a2:b2].mean(axis=0)
    np.testing.assert_allclose(seq.hand_targets[:b1, 0], np.tile(first, (b1, 1)), atol=1e-12)  # before and in
    np.testing.assert_allclose(seq.hand_targets[b1:b2, 0], np.tile(second, (b2 - b1, 1)), atol=1e-12)  # next
    assert np.isnan(seq.hand_targets[b2:, 0]).all()
    assert seq.interaction == "right_hand" and seq.meta["clip"] == "sub/contacts.asset"
    assert seq.meta["hand_contacts"]["right"] == {"source": "contact sensor on right_wrist", "runs": 2, "frames": 10}


def test_split_json_is_honoured_over_clips_found_in_sub_folders(stool_dir, other_dir):
    sequences, split = stool_dir
    assert sorted(sequences) == ["contacts", "motiondata_fixture"]
    assert split == {"train": ["motiondata_fixture"], "test": ["contacts"]}
    assert other_dir[1] is None  # no split.json: build_dataset draws one


def test_a_mesh_beside_the_clip_comes_into_the_chair_frame_in_place_with_outward_normals(mesh_dir):
    seq = mesh_dir[0]["fixture"]
    expected, _ = _chair_in_chair_frame()
    got = seq.chair_vertices
    gap = np.linalg.norm(got[:, None] - expected[None], axis=-1)
    assert gap.min(axis=1).max() < 1e-5 and gap.min(axis=0).max() < 1e-5  # the same corners (file: 6 decimals)
    assert _signed_volume(got, seq.chair_triangles) == pytest.approx(_parts_volume(), rel=1e-4)  # outward
    chair = seq.meta["chair"]
    assert chair["facing"] == "from backrest" and chair["yaw_deg"] == pytest.approx(YAW_DEG, abs=1e-3)
    assert chair["mesh"].endswith("fixture.obj") and chair["seated_pelvis_outside_footprint_m"] == 0.0
    # the motion moved by the same transform: the world pelvis (by hand) into the known chair frame
    pelvis = (_unity_pelvis(FIXTURE) - ORIGIN) @ _rz(YAW_DEG)  # R^T (p - o), row-wise
    np.testing.assert_allclose(seq.motion.joints[:, 0], pelvis, atol=1e-4)
    assert seq.motion.joints[-1, 0, 2] - SEAT_TOP_M > 0.05 and np.abs(seq.motion.joints[-1, 0, :2]).max() < 0.1
    assert seq.interaction == "no_contact"


def test_sensor_targets_are_projected_onto_a_real_chair_or_kept_and_counted_when_too_far(mesh_dir):
    seq = mesh_dir[0]["contacts"]
    chair = ChairMesh(seq.chair_vertices, seq.chair_triangles)
    wrist = seq.motion.joints[:, JOINT_INDEX["right_wrist"]]
    (a1, b1), (a2, b2) = RIGHT_RUNS
    far, near = seq.hand_targets[a1, 0], seq.hand_targets[a2, 0]
    np.testing.assert_allclose(far, wrist[a1:b1].mean(axis=0), atol=1e-12)  # 10+ cm off the chair: kept
    assert chair.distance(far[None])[0] > 0.10
    mean = wrist[a2:b2].mean(axis=0)
    assert 0.0 < _box_distance(mean, *PANEL) < 0.10  # near the side panel ...
    assert chair.distance(near[None])[0] < 1e-4 and near[1] == pytest.approx(PANEL_FACE_Y_M, abs=1e-4)  # ... onto it
    np.testing.assert_allclose(near[[0, 2]], mean[[0, 2]], atol=1e-4)
    right = seq.meta["hand_contacts"]["right"]
    assert right["projected"] == 1 and len(right["kept_off_surface"]) == 1 and "run 0" in right["kept_off_surface"][0]
    assert seq.interaction == "right_hand"


def test_without_wrist_sensors_the_hand_contacts_come_from_the_geometry(mesh_dir):
    seq = mesh_dir[0]["no_wrists"]
    assert seq.meta["hand_contacts"]["right"]["source"].startswith("synth.labels.interaction_labels")
    distance = _box_distance(seq.motion.joints[:, JOINT_INDEX["right_hand"]], *PANEL)
    assert (distance < 0.04).sum() >= 6  # the right hand rests by the panel long enough to count
    assert seq.hand_contacts[distance < 0.04, 0].all() and not seq.hand_contacts[distance > 0.06, 0].any()
    assert not seq.hand_contacts[:, 1].any() and seq.interaction == "right_hand"


def test_a_clip_that_never_sits_is_locomotion_beside_a_stool_facing_its_path(other_dir):
    from jobs.dataset import STOOL_OFF_PATH_M

    seq = other_dir[0]["walk"]
    assert seq.interaction == "locomotion" and seq.meta["seated_frames"] == 0
    assert seq.meta["seated_from"].startswith("never") and "never sits" in seq.meta["chair"]["placement"]
    pelvis = seq.motion.joints[:, 0]
    np.testing.assert_allclose(pelvis[:, 0], STOOL_OFF_PATH_M, atol=1e-6)  # the path 1 m in front of the stool
    assert np.ptp(pelvis[:, 1]) == pytest.approx(0.04 * (FRAMES - 1), abs=1e-6)  # walking across it
    assert abs(pelvis[:, 1].mean()) < 1e-6  # passing the stool at the path's midpoint
    assert seq.meta["chair"]["seat_height_m"] == pytest.approx(0.45)


def test_a_60_hz_clip_is_resampled_to_30_fps_with_its_sensor_flags_at_the_nearest_frame(other_dir):
    seq = other_dir[0]["hz60"]
    assert seq.motion.frame_count == 12 and np.allclose(np.diff(seq.motion.time), 1 / 30)
    assert seq.meta["motiondata"]["framerate"] == 60.0
    native = np.zeros(FRAMES, bool)
    for a, b in RIGHT_RUNS:
        native[a:b] = True
    np.testing.assert_array_equal(seq.hand_contacts[:, 0], native[::2])


def test_every_sequence_of_a_clip_is_a_sequence_of_its_own(other_dir):
    sequences = other_dir[0]
    assert "two" not in sequences
    assert sequences["two_seq0"].motion.frame_count == 24 and sequences["two_seq1"].motion.frame_count == 12
    assert sequences["two_seq1"].meta["motiondata"]["sequence"] == [1, 12]


def test_a_sequence_passes_through_the_feature_extractor_with_finite_features(mesh_dir):
    from synth.features import FeatureExtractor

    seq = mesh_dir[0]["contacts"]
    f = FeatureExtractor(ChairMesh(seq.chair_vertices, seq.chair_triangles)).features(
        seq.motion, hand_contacts=seq.hand_contacts, hand_targets=seq.hand_targets)
    assert f.frame_count == FRAMES and not f.resampled
    assert np.isfinite(f.posenet_input()).all() and np.isfinite(f.controlnet).all()
    np.testing.assert_array_equal(f.labels[:, 1].astype(bool), seq.hand_contacts[:, 0])  # the sensor's flags


def test_the_sequences_are_valid_for_the_layout_written_and_read_back_with_json_meta(stool_dir, mesh_dir, tmp_path):
    from ingest.dataset_files import read_sequence, write_sequence

    for seq in [*stool_dir[0].values(), *mesh_dir[0].values()]:
        json.dumps(seq.meta)  # the manifest and meta.json hold it
    seq = mesh_dir[0]["contacts"]
    write_sequence(tmp_path, seq)
    back = read_sequence(tmp_path, seq.name)
    np.testing.assert_array_equal(back.hand_contacts, seq.hand_contacts)
    np.testing.assert_allclose(back.hand_targets, seq.hand_targets)
    np.testing.assert_allclose(back.motion.joints, seq.motion.joints, atol=1e-9)
    assert back.interaction == "right_hand"


def test_dataset_build_from_motiondata_writes_features_with_the_clips_split_through_the_cli(clips, tmp_path):
    import cli

    root = tmp_path / "clips"
    (root / "sub").mkdir(parents=True)
    shutil.copy(clips["fixture"], root / "motiondata_fixture.asset")
    shutil.copy(clips["contacts"], root / "sub" / "contacts.asset")
    (root / "split.json").write_text(json.dumps({"train": ["motiondata_fixture"], "test": ["contacts"]}))
    out = tmp_path / "features"
    assert cli.main(["dataset", "build", "--from", f"motiondata:{root}", "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"] == f"motiondata {root}"
    assert manifest["split"] == {"train": ["motiondata_fixture"], "test": ["contacts"]}
    with np.load(out / "contacts.npz") as f:
        assert f["hand_contacts"].any() and np.isfinite(f["C"]).all()
