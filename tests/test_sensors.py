"""The chair sensors I (interaction voxels) and E (environment cylinder) against hand-computed cases.

Ground truth: an L-shaped box chair (a 0.4 m seat block, a backrest block standing on its rear tenth)
placed off the scene axes, so the voxel grid, its occupancies and the cylinder's points can be
worked out by hand; single boxes at a known place around a known root for the environment.
"""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError, UsageError
from fusion.align import RigidTransform, yaw_matrix
from synth.chair import ChairMesh, box_mesh, merge_meshes, mesh_is_closed, winding_number
from synth.sensors import (
    ENVIRONMENT_SIZE,
    INTERACTION_SIZE,
    EnvironmentSensor,
    EnvironmentSettings,
    InteractionSensor,
    InteractionSettings,
    chair_distance,
    environment_sensor,
    interaction_sensor,
    root_frames,
    split_interaction,
)

PLACEMENT = RigidTransform(yaw_matrix(np.radians(40.0)), np.array([1.5, -0.7, 0.0]))
SEAT = ([-0.2, -0.2, 0.0], [0.2, 0.2, 0.4])
BACK = ([-0.2, -0.2, 0.4], [-0.1, 0.2, 0.8])
# the default grid over the bounding box [-0.2, 0.2] x [-0.2, 0.2] x [0, 0.8]: cells 0.05 x 0.05 x 0.1 m
CELL = np.array([0.05, 0.05, 0.1])
R = 0.1  # the longest cell edge
ATOL = 1e-5  # open3d answers in float32


def l_chair(placement: RigidTransform = PLACEMENT) -> ChairMesh:
    v, f = merge_meshes([box_mesh(*SEAT), box_mesh(*BACK)])
    return ChairMesh(v, f, placement, name="L chair")


def box_chair(lo, hi, placement: RigidTransform | None = None) -> ChairMesh:
    v, f = box_mesh(lo, hi)
    return ChairMesh(v, f, placement or RigidTransform.identity(), name="box")


def voxel(ix: int, iy: int, iz: int, n: int = 8) -> int:
    return (ix * n + iy) * n + iz


def centre(ix: int, iy: int, iz: int) -> np.ndarray:
    return np.array([-0.2, -0.2, 0.0]) + (np.array([ix, iy, iz]) + 0.5) * CELL


# ---- sizes -------------------------------------------------------------------------------------------
def test_published_sizes_are_2048_interaction_and_2034_environment_values():
    chair = l_chair()
    assert INTERACTION_SIZE == 2048 and ENVIRONMENT_SIZE == 2034
    assert EnvironmentSettings().ring_counts == (0, 6, 13, 19, 25, 31, 38, 44, 50)
    assert EnvironmentSettings().points_per_layer == 226
    assert EnvironmentSettings().reach_m == pytest.approx(0.1768, abs=1e-4)  # the published 0.177 m
    assert interaction_sensor(chair, [0.0, 0.0, 0.0], root_yaw=0.0).shape == (2048,)
    assert environment_sensor(chair, [0.0, 0.0, 0.0], root_yaw=0.0).shape == (2034,)
    roots = np.zeros((7, 3))
    assert InteractionSensor(chair).sense(roots, root_yaw=np.zeros(7)).shape == (7, 2048)
    assert EnvironmentSensor(chair).sense(roots, root_yaw=np.zeros(7)).shape == (7, 2034)


def test_options_change_sizes_consistently():
    chair = l_chair()
    small = InteractionSettings(cells=4)
    assert small.size == 4 ** 3 * 4
    assert interaction_sensor(chair, [0.0, 0.0, 0.0], root_yaw=0.0, settings=small).shape == (256,)
    cylinder = EnvironmentSettings(radius_m=1.0, rings=5, height_m=1.0, layers=3)
    assert cylinder.ring_counts == (0, 6, 13, 19, 25)  # same counts: rings 0.25 m apart again
    assert cylinder.size == 3 * 63
    sensor = EnvironmentSensor(chair, cylinder)
    assert sensor.sense(np.zeros((2, 3)), root_yaw=[0.0, 1.0]).shape == (2, 189)
    assert np.allclose(np.unique(np.round(sensor.points[:, 2], 9)), [0.0, 0.5, 1.0])
    assert np.allclose(np.unique(np.round(np.hypot(*sensor.points[:, :2].T), 9)), [0.25, 0.5, 0.75, 1.0])
    coarse = EnvironmentSettings(radius_m=2.0, rings=5)  # rings 0.5 m apart: spheres twice as large
    assert coarse.reach_m == pytest.approx(0.5 * np.sqrt(2) / 2)
    assert EnvironmentSettings(sphere_radius_m=0.3).reach_m == 0.3
    assert EnvironmentSettings(layers=1, height_m=0.0).size == 226


# ---- I: the interaction voxels -----------------------------------------------------------------------
def test_voxel_occupancy_is_1_inside_the_chair_half_at_r_over_2_and_0_far():
    sensor = InteractionSensor(l_chair())
    occ = sensor.occupancy
    assert sensor.reach_m == pytest.approx(R) and np.allclose(sensor.cell_m, CELL)
    # inside the seat block (z = 0.05, d = 0): full
    assert occ[voxel(4, 4, 0)] == pytest.approx(1.0, abs=ATOL)
    # inside the backrest (x = -0.175, z = 0.75), standing on the seat: full despite the touching faces
    assert occ[voxel(0, 3, 7)] == pytest.approx(1.0, abs=ATOL)
    # (0.175, 0.175, 0.45): 0.05 m = r / 2 above the seat top, 0.275 m from the backrest: 1 - 0.5
    assert np.allclose(centre(7, 7, 4), [0.175, 0.175, 0.45])
    assert occ[voxel(7, 7, 4)] == pytest.approx(0.5, abs=ATOL)
    # (0.025, 0, 0.45): 0.05 m above the seat, 0.125 m from the backrest: the seat counts
    assert occ[voxel(4, 4, 4)] == pytest.approx(0.5, abs=ATOL)
    # (0.175, y, 0.75): 0.35 m above the seat, 0.275 m in front of the backrest: empty
    assert occ[voxel(7, 3, 7)] == 0.0
    # every voxel centre inside a block (the seat's lower half, the backrest's two rear columns) reads 1
    ix, _, iz = np.unravel_index(np.arange(512), (8, 8, 8))
    inside = (iz < 4) | (ix < 2)
    assert np.allclose(occ[inside], 1.0, atol=ATOL) and np.all(occ[~inside] < 1.0)
    assert sensor.solid


def test_voxel_grid_spans_the_bounding_box_in_the_chair_frame_x_slowest_then_per_voxel_xyz_occupancy():
    sensor = InteractionSensor(l_chair())
    values = sensor.sense(relative_to="chair")
    assert values.shape == (2048,) and values.dtype == np.float32
    assert np.allclose(values[4 * voxel(7, 7, 4): 4 * voxel(7, 7, 4) + 4], [0.175, 0.175, 0.45, 0.5], atol=ATOL)
    assert np.allclose(values[4 * voxel(0, 0, 1): 4 * voxel(0, 0, 1) + 3], [-0.175, -0.175, 0.15])
    centres, occ = split_interaction(values)
    assert np.allclose(centres.min(axis=0), [-0.175, -0.175, 0.05]) and np.allclose(centres.max(axis=0), [0.175, 0.175, 0.75])
    assert np.allclose(occ, sensor.occupancy, atol=1e-6)
    # the chair frame does not care where the chair stands
    elsewhere = InteractionSensor(l_chair(RigidTransform(yaw_matrix(2.0), np.array([-3.0, 4.0, 0.0]))))
    assert np.array_equal(elsewhere.sense(relative_to="chair"), values)
    # with T roots: the same row per frame, so it lines up with PoseNet's frames
    rows = sensor.sense(np.zeros((3, 3)), root_yaw=np.zeros(3), relative_to="chair")
    assert rows.shape == (3, 2048) and np.array_equal(rows[2], values)


def test_fixed_cube_option_gives_cubic_cells_centred_on_the_chair():
    sensor = InteractionSensor(l_chair(), InteractionSettings(cube_size_m=1.0))
    assert np.allclose(sensor.cell_m, 0.125) and sensor.reach_m == pytest.approx(0.125)
    assert np.allclose(sensor.centres.mean(axis=0), [0.0, 0.0, 0.4])  # the bounding box's centre
    # voxel (5, 4, 4) at (0.1875, 0.0625, 0.4625): 0.0625 m = r / 2 above the seat top
    assert np.allclose(sensor.centres[voxel(5, 4, 4)], [0.1875, 0.0625, 0.4625])
    assert sensor.occupancy[voxel(5, 4, 4)] == pytest.approx(0.5, abs=ATOL)
    # voxel (4, 4, 0) at z = -0.0375 under the seat (the floor is no obstacle): 1 - 0.0375 / 0.125
    assert sensor.occupancy[voxel(4, 4, 0)] == pytest.approx(0.7, abs=ATOL)
    assert sensor.occupancy[voxel(0, 0, 7)] == 0.0  # a corner of the cube, far from the chair


def test_voxel_centres_relative_to_the_root_move_and_rotate_with_the_root():
    chair = l_chair()
    sensor = InteractionSensor(chair)
    scene = chair.to_scene(sensor.centres)
    root, yaw = np.array([0.3, 0.9, 0.0]), 0.7
    centres, occ = split_interaction(sensor.sense(root, root_yaw=yaw))
    assert np.allclose(centres, (scene - root) @ yaw_matrix(yaw), atol=1e-6)  # R^T (c - p)
    assert np.allclose(occ, sensor.occupancy, atol=1e-6)
    # stepping 1 m along the facing direction brings every voxel 1 m closer along root x
    ahead, _ = split_interaction(sensor.sense(root + yaw_matrix(yaw)[:, 0], root_yaw=yaw))
    assert np.allclose(ahead, centres - [1.0, 0.0, 0.0], atol=1e-5)
    # turning the root by +30 deg turns the chair by -30 deg in the root frame
    turned, _ = split_interaction(sensor.sense(root, root_yaw=yaw + np.radians(30.0)))
    assert np.allclose(turned, centres @ yaw_matrix(np.radians(30.0)), atol=1e-5)
    # moving chair and character together changes nothing
    move = RigidTransform(yaw_matrix(-1.1), np.array([2.0, 0.5, 0.0]))
    moved = InteractionSensor(l_chair(move.compose(PLACEMENT))).sense(move.apply(root), move.rotation @ yaw_matrix(yaw))
    assert np.allclose(moved, sensor.sense(root, root_yaw=yaw), atol=1e-5)


def test_frames_at_once_equal_frames_one_by_one_and_yaw_equals_its_rotation():
    chair = l_chair()
    rng = np.random.default_rng(3)
    roots = np.column_stack([rng.uniform(-2, 4, (20, 2)), np.zeros(20)])
    yaws = rng.uniform(-np.pi, np.pi, 20)
    interaction, environment = InteractionSensor(chair), EnvironmentSensor(chair)
    i_all, e_all = interaction.sense(roots, root_yaw=yaws), environment.sense(roots, root_yaw=yaws)
    for t in (0, 7, 19):
        assert np.array_equal(i_all[t], interaction.sense(roots[t], root_yaw=yaws[t]))
        assert np.array_equal(e_all[t], environment.sense(roots[t], root_yaw=yaws[t]))
    assert np.allclose(interaction.sense(roots, yaw_matrix(yaws)), i_all, atol=1e-6)
    assert np.allclose(environment.sense(roots, yaw_matrix(yaws)), e_all, atol=1e-6)
    # one root position with T facings broadcasts
    assert environment.sense(roots[0], root_yaw=yaws).shape == (20, 2034)
    # more frames than one culling chunk (1,024): the rows stay in their frames
    many = np.repeat(roots, 60, axis=0)
    rows = environment.sense(many, root_yaw=np.repeat(yaws, 60))
    assert rows.shape == (1200, 2034) and np.array_equal(rows[::60], e_all) and np.array_equal(rows[1199], e_all[19])


def test_points_inside_touching_parts_of_a_box_built_chair_read_as_inside():
    # seat, backrest against its rear face and four legs under it: parts that touch along faces,
    # where a single parity ray miscounts the coincident faces
    seat = ([-0.225, -0.225, 0.39], [0.225, 0.225, 0.45])
    back = ([-0.275, -0.225, 0.39], [-0.225, 0.225, 0.95])
    legs = [([x, y, 0.0], [x + 0.03, y + 0.03, 0.39]) for x in (-0.225, 0.195) for y in (-0.225, 0.195)]
    parts = [seat, back, *legs]
    chair = ChairMesh(*merge_meshes([box_mesh(*b) for b in parts]), name="four-legged chair")
    points = np.random.default_rng(1).uniform(*chair.bounds, (20000, 3))
    truth = np.zeros(len(points), bool)
    for lo, hi in parts:
        truth |= np.all((points >= lo) & (points <= hi), axis=1)
    assert mesh_is_closed(chair)
    assert np.array_equal(chair_distance(chair, points, solid=True) == 0.0, truth)
    outside = ~truth
    assert np.allclose(chair_distance(chair, points[outside], solid=True), chair.distance(points[outside]))
    # the winding number: 1 in one part, 0 outside, 2 where two parts overlap, sign by orientation
    v, f = merge_meshes([box_mesh([0, 0, 0], [1, 1, 1]), box_mesh([0.5, 0, 0], [1.5, 1, 1])])
    two = ChairMesh(v, f)
    assert np.allclose(winding_number(two, [[0.25, 0.5, 0.5], [0.75, 0.5, 0.5], [3.0, 0.5, 0.5]]), [1, 2, 0], atol=1e-9)
    assert np.allclose(winding_number(ChairMesh(v, f[:, ::-1].copy()), [[0.25, 0.5, 0.5]]), [-1], atol=1e-9)


def test_an_open_mesh_has_no_inside_and_reads_its_unsigned_distance():
    v, f = box_mesh([-0.2, -0.2, 0.0], [0.2, 0.2, 0.4])
    lid = np.all(v[f][:, :, 2] == 0.4, axis=1)
    open_box = ChairMesh(v, f[~lid], name="open box")  # the top face removed
    assert not mesh_is_closed(open_box) and mesh_is_closed(box_chair(*SEAT))
    sensor = InteractionSensor(open_box)
    assert not sensor.solid
    # cells 0.05 m: voxel (3, 3, 3) at (-0.025, -0.025, 0.175) is 0.175 m from the nearest wall
    assert sensor.occupancy[voxel(3, 3, 3)] == 0.0
    # voxel (0, 4, 4) at x = -0.175: 0.025 m from the wall x = -0.2: 1 - 0.025 / 0.05
    assert sensor.occupancy[voxel(0, 4, 4)] == pytest.approx(0.5, abs=ATOL)
    forced = InteractionSensor(box_chair(*SEAT), InteractionSettings(solid=False))
    assert forced.occupancy[voxel(3, 3, 3)] == 0.0


# ---- E: the environment cylinder ---------------------------------------------------------------------
def test_environment_sees_a_box_1m_in_front_in_ring_4_layer_2_angle_0_and_nothing_behind():
    root, yaw = np.array([2.0, -1.0, 0.0]), np.radians(30.0)
    facing = yaw_matrix(yaw)
    # a 0.1 m box centred 1 m ahead of the root, 0.5 m up, turned with the character
    box = box_chair([-0.05, -0.05, -0.05], [0.05, 0.05, 0.05], RigidTransform(facing, root + facing @ [1.0, 0.0, 0.5]))
    sensor = EnvironmentSensor(box)
    values = sensor.sense(root, root_yaw=yaw)
    seen = np.flatnonzero(values > 0)
    assert len(seen) == 1  # the neighbours on the ring, layer and rings around are >= 0.2 m off
    (i,) = seen
    assert (sensor.layer[i], sensor.ring[i], sensor.angle_rad[i]) == (2, 4, 0.0)
    assert i == 2 * 226 + (0 + 6 + 13 + 19) + 0  # layer 2, after rings 0-3, the first point of ring 4
    assert values[i] == pytest.approx(1.0)  # the point lies inside the box
    # turned around, the character has the box behind it: only points behind see it
    behind = sensor.sense(root, root_yaw=yaw + np.pi)
    assert np.all(sensor.points[behind > 0, 0] < -0.9) and behind.max() > 0.5


def test_an_environment_point_a_tenth_of_a_metre_from_a_face_stores_1_minus_d_over_the_sphere_radius():
    # the face x = 1.1 m faces the point (1, 0, 0.5) of ring 4, layer 2, angle 0 of a root at the origin
    box = box_chair([1.1, -0.3, 0.3], [1.5, 0.3, 0.7])
    sensor = EnvironmentSensor(box)
    values = sensor.sense([0.0, 0.0, 0.0], root_yaw=0.0)
    i = 2 * 226 + 38
    assert np.allclose(sensor.points[i], [1.0, 0.0, 0.5])
    assert values[i] == pytest.approx(1.0 - 0.1 / (0.25 * np.sqrt(2) / 2), abs=ATOL)
    assert np.all(values[sensor.points[:, 0] < 0] == 0.0)


def test_skipping_points_far_from_the_chair_changes_no_value():
    chair = l_chair()
    sensor = EnvironmentSensor(chair)
    rng = np.random.default_rng(5)
    roots = np.column_stack([rng.uniform(0.0, 3.0, (30, 2)) - [0.0, 2.2], np.zeros(30)])
    yaws = rng.uniform(-np.pi, np.pi, 30)
    values = sensor.sense(roots, root_yaw=yaws)
    every = chair.to_chair(sensor.points_scene(roots, root_yaw=yaws)).reshape(-1, 3)
    brute = np.clip(1.0 - chair_distance(chair, every, solid=True) / sensor.reach_m, 0.0, 1.0).reshape(30, -1)
    assert np.allclose(values, brute, atol=1e-6)
    assert values.dtype == np.float32 and (values > 0).sum() > 50 and values.max() == 1.0


# ---- bad input ---------------------------------------------------------------------------------------
def test_a_nan_root_is_an_input_error_naming_the_frame():
    roots = np.zeros((5, 3))
    roots[3, 1] = np.nan
    with pytest.raises(InputError, match="root_position of frame 3 is not finite"):
        EnvironmentSensor(l_chair()).sense(roots, root_yaw=np.zeros(5))
    with pytest.raises(InputError, match="root_yaw of frame 1 is not finite"):
        InteractionSensor(l_chair()).sense(np.zeros((5, 3)), root_yaw=[0.0, np.inf, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"root_position": np.zeros((4, 2)), "root_yaw": np.zeros(4)}, r"root_position must be \(3,\) or \(T, 3\)"),
    ({"root_position": np.zeros(3), "root_rotation": np.eye(4)}, r"root_rotation must be \(3, 3\)"),
    ({"root_position": np.zeros(3), "root_yaw": np.zeros((2, 2))}, "root_yaw must be a number or"),
    ({"root_position": np.zeros((4, 3)), "root_yaw": np.zeros(3)}, "4 frames and the root's facing 3"),
    ({"root_position": np.zeros(3)}, "exactly one of root_rotation"),
    ({"root_position": np.zeros(3), "root_rotation": np.eye(3), "root_yaw": 0.0}, "exactly one of root_rotation"),
    ({"root_position": np.zeros(3), "root_rotation": 2.0 * np.eye(3)}, "frame 0 is not a rotation"),
    ({"root_position": np.zeros((0, 3)), "root_yaw": np.zeros(0)}, "no frames"),
])
def test_wrong_root_shapes_and_matrices_are_usage_errors(kwargs, message):
    with pytest.raises(UsageError, match=message):
        root_frames(**kwargs)
    with pytest.raises(UsageError, match=message):
        EnvironmentSensor(l_chair()).sense(**kwargs)


def test_bad_settings_and_arguments_are_usage_errors():
    with pytest.raises(UsageError, match="cells must be an integer of at least 1"):
        InteractionSettings(cells=0)
    with pytest.raises(UsageError, match="cube_size_m must be a finite positive"):
        InteractionSettings(cube_size_m=-1.0)
    with pytest.raises(UsageError, match="rings must be an integer of at least 2"):
        EnvironmentSettings(rings=1)
    with pytest.raises(UsageError, match="height_m must be a finite positive"):
        EnvironmentSettings(height_m=0.0)
    with pytest.raises(UsageError, match="sphere_radius_m must be a finite positive"):
        EnvironmentSettings(sphere_radius_m=float("nan"))
    with pytest.raises(UsageError, match="solid must be True, False or None"):
        EnvironmentSettings(solid="yes")
    with pytest.raises(UsageError, match="relative_to must be one of root, chair"):
        InteractionSensor(l_chair()).sense(np.zeros(3), root_yaw=0.0, relative_to="pelvis")
    with pytest.raises(UsageError, match="needs root_position"):
        InteractionSensor(l_chair()).sense()
    with pytest.raises(UsageError, match="must be a synth.chair.ChairMesh"):
        EnvironmentSensor("chair.ply")
    with pytest.raises(UsageError, match="interaction values come in fours"):
        split_interaction(np.zeros(10))
