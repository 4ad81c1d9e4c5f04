"""The chair frame of a mesh that comes without one (synth.chair.estimate_chair_frame): seat height,
origin and facing recovered from the geometry of box chairs and generated chairs placed at known yaws
and offsets, the documented choices for backless seats, and meshes without a seat refused.

Ground truth: the placement each mesh was moved by; composing the estimate with it must give the
identity (within the tolerances below).
"""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from core.errors import InputError
from fusion.align import RigidTransform, yaw_matrix
from sim.chairs import ChairParameters, chair_mesh, random_chair_parameters
from synth.chair import box_mesh, estimate_chair_frame, merge_meshes


def placed(vertices: np.ndarray, yaw_deg: float, offset) -> tuple[np.ndarray, RigidTransform]:
    """The chair-frame vertices moved into a mesh's own coordinates by a yaw and an offset."""
    placement = RigidTransform(yaw_matrix(np.radians(yaw_deg)), np.asarray(offset, dtype=np.float64))
    return placement.apply(vertices), placement


def residual(estimate: RigidTransform, placement: RigidTransform) -> tuple[float, float]:
    """(yaw error deg, origin error m) of estimate o placement, which is the identity when all is right."""
    both = estimate.compose(placement)
    assert np.allclose(both.rotation[2], [0, 0, 1]) and np.allclose(both.rotation[:, 2], [0, 0, 1])  # a yaw only
    yaw_error = float(np.degrees(np.arctan2(both.rotation[1, 0], both.rotation[0, 0])))
    return yaw_error, float(np.linalg.norm(both.translation))


def box_chair(seat_height=0.46, width=0.5, depth=0.44, back=True, legs=True):
    """A box seat on four box legs, with a box backrest at -x: the chair frame by construction."""
    hw, hd, t = 0.5 * width, 0.5 * depth, 0.04
    parts = [box_mesh((-hd, -hw, seat_height - 0.05), (hd, hw, seat_height))]
    if legs:
        parts += [box_mesh((x, y, 0.0), (x + t, y + t, seat_height - 0.05))
                  for x in (-hd, hd - t) for y in (-hw, hw - t)]
    if back:
        parts.append(box_mesh((-hd - t, -hw, seat_height - 0.05), (-hd, hw, seat_height + 0.45)))
    return merge_meshes(parts)


# ---- box chairs ---------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw_deg,offset", [(37.0, (1.2, -0.7, 0.3)), (-150.0, (-2.0, 0.4, -1.1)),
                                            (90.0, (0.0, 0.0, 0.0))])
def test_a_box_chair_with_a_back_at_a_known_yaw_and_offset_is_recovered_within_1_deg_and_1_cm(yaw_deg, offset):
    v, f = box_chair()
    moved, placement = placed(v, yaw_deg, offset)
    estimate, info = estimate_chair_frame(moved, f)
    yaw_error, origin_error = residual(estimate, placement)
    assert abs(yaw_error) < 1.0 and origin_error < 0.01
    assert info["facing"] == "from backrest"
    assert info["seat_height_m"] == pytest.approx(0.46, abs=0.01)
    assert info["yaw_deg"] == pytest.approx(yaw_deg, abs=1.0)
    assert np.allclose(info["origin_m"], placement.translation, atol=0.01)  # the floor under the seat centre
    assert info["seat_area_m2"] == pytest.approx(0.5 * 0.44, rel=0.01)


@pytest.mark.parametrize("yaw_deg,flipped", [(20.0, False), (-60.0, False), (160.0, True), (-100.0, True)])
def test_a_backless_bench_faces_across_its_longer_side_with_the_sign_towards_the_mesh_x(yaw_deg, flipped):
    v, f = box_chair(width=1.2, depth=0.40, back=False)
    moved, placement = placed(v, yaw_deg, (0.5, 0.5, 0.0))
    estimate, info = estimate_chair_frame(moved, f)
    yaw_error, origin_error = residual(estimate, placement)
    assert abs(abs(yaw_error) - (180.0 if flipped else 0.0)) < 1.0 and origin_error < 0.01
    assert info["facing"].startswith("ambiguous: no backrest; x forward across the seat's longer side")


def test_a_square_stool_keeps_the_mesh_x_axis_and_says_the_facing_is_ambiguous():
    v, f = box_chair(width=0.40, depth=0.40, back=False)
    moved, placement = placed(v, 33.0, (1.0, 2.0, 0.5))
    estimate, info = estimate_chair_frame(moved, f)
    assert np.allclose(estimate.rotation, np.eye(3))
    assert np.allclose(estimate.apply(placement.translation), 0.0, atol=1e-9)
    assert info["facing"].startswith("ambiguous: no backrest and a round or square seat")


def test_a_seat_block_without_legs_is_found_and_its_origin_is_on_the_floor():
    v, f = merge_meshes([box_mesh((-0.2, -0.25, 0.0), (0.2, 0.25, 0.42)),
                         box_mesh((-0.25, -0.25, 0.0), (-0.2, 0.25, 0.80))])
    estimate, info = estimate_chair_frame(v, f)
    assert info["seat_height_m"] == pytest.approx(0.42) and info["facing"] == "from backrest"
    assert np.allclose(estimate.rotation, np.eye(3)) and np.allclose(estimate.translation, 0.0, atol=1e-9)


# ---- generated chairs ---------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(40))
def test_generated_chairs_at_random_yaws_and_offsets_give_back_their_frame(seed):
    params = random_chair_parameters(seed)
    v, f = chair_mesh(params)
    rng = np.random.default_rng(1000 + seed)
    moved, placement = placed(v, rng.uniform(-180.0, 180.0), rng.uniform(-3.0, 3.0, 3))
    estimate, info = estimate_chair_frame(moved, f)
    yaw_error, origin_error = residual(estimate, placement)
    assert info["seat_height_m"] == pytest.approx(params.seat_height_m, abs=0.01)
    assert origin_error < 0.01  # the origin does not depend on the facing
    if params.back:
        assert info["facing"] == "from backrest" and abs(yaw_error) < 2.0
    else:
        assert info["facing"].startswith("ambiguous")


def test_a_finely_tessellated_noisy_armchair_still_gives_its_frame_within_2_deg_and_1_cm():
    # a scan is many small, slightly uneven triangles rather than a few exact boxes
    params = ChairParameters(armrests=True, seat_width_m=0.56, back_tilt_deg=14.0)
    v, f = chair_mesh(params)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    mesh = mesh.subdivide_midpoint(number_of_iterations=4)
    fine_v, fine_f = np.asarray(mesh.vertices), np.asarray(mesh.triangles).astype(np.int64)
    fine_v = fine_v + np.random.default_rng(3).normal(0.0, 0.001, fine_v.shape)
    moved, placement = placed(fine_v, -123.0, (0.8, -1.5, 0.2))
    estimate, info = estimate_chair_frame(moved, fine_f)
    yaw_error, origin_error = residual(estimate, placement)
    assert len(fine_f) > 10_000
    assert abs(yaw_error) < 2.0 and origin_error < 0.01 and info["facing"] == "from backrest"
    assert info["seat_height_m"] == pytest.approx(params.seat_height_m, abs=0.01)


# ---- meshes that are no chair -------------------------------------------------------------------
@pytest.mark.parametrize("what,mesh", [
    ("a tall thin pole", box_mesh((0, 0, 0), (0.04, 0.04, 1.2))),
    ("a floor tile", box_mesh((0, 0, 0), (1.0, 1.0, 0.02))),
    ("a table top above seat height", merge_meshes([box_mesh((0, 0, 0), (0.05, 0.05, 0.72)),
                                                    box_mesh((-0.4, -0.4, 0.72), (0.45, 0.45, 0.75))])),
    ("a seat too small to sit on", merge_meshes([box_mesh((0, 0, 0), (0.05, 0.05, 0.40)),
                                                 box_mesh((-0.05, -0.05, 0.40), (0.10, 0.10, 0.45))])),
])
def test_a_mesh_without_a_seat_is_refused_with_one_sentence_naming_the_search(what, mesh):
    with pytest.raises(InputError, match="the mesh has no seat") as err:
        estimate_chair_frame(*mesh)
    assert "\n" not in str(err.value) and "0.30 and 0.70 m" in str(err.value), what


def test_malformed_arrays_are_refused_as_input():
    with pytest.raises(InputError):
        estimate_chair_frame(np.zeros((4, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(InputError):
        estimate_chair_frame(np.eye(3), np.array([[0, 1, 5]]))
