"""Contact projection (supplementary section 4) and capsule penetration into a chair (synth/contact.py)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from body.capsules import CAPSULES, capsule_radii
from body.skeleton import skeleton_from_height
from core.errors import InputError, UsageError
from fusion.align import RigidTransform, yaw_matrix
from sim.capture import Chair, sitting_motion
from synth.chair import ChairMesh, box_mesh, merge_meshes
from synth.contact import PROJECTION_RADIUS_M, capsule_penetration, project_contacts

SEAT = ([-0.25, -0.25, 0.40], [0.25, 0.25, 0.45])


def seat_chair(placement: RigidTransform | None = None) -> ChairMesh:
    v, f = box_mesh(*SEAT)
    return ChairMesh(v, f, placement or RigidTransform.identity(), name="seat box")


def test_a_contact_9_9_cm_from_the_seat_snaps_onto_it_and_one_10_1_cm_away_is_dropped_with_a_message():
    chair = seat_chair()
    near, far = [0.0, 0.0, 0.45 + 0.099], [0.1, 0.05, 0.45 + 0.101]
    out = project_contacts(chair, np.array([near, far]), names=("right_hand", "left_hand"))
    assert out.kept.tolist() == [True, False]
    np.testing.assert_allclose(out.points[0], [0.0, 0.0, 0.45], atol=1e-6)  # the nearest surface point
    assert np.isnan(out.points[1]).all()
    np.testing.assert_allclose(out.distance_m, [0.099, 0.101], atol=1e-6)
    assert len(out.messages) == 1 and "left_hand" in out.messages[0] and "10.1 cm" in out.messages[0]


def test_a_contact_beside_the_seat_edge_snaps_to_the_edge_not_the_top():
    out = project_contacts(seat_chair(), np.array([[0.30, 0.0, 0.43]]))  # 5 cm in front of the front face
    np.testing.assert_allclose(out.points[0], [0.25, 0.0, 0.43], atol=1e-6)
    assert out.distance_m[0] == pytest.approx(0.05, abs=1e-6) and out.kept[0]


def test_projection_refuses_non_finite_points_and_bad_shapes():
    with pytest.raises(InputError, match="contact proposal 1"):
        project_contacts(seat_chair(), np.array([[0, 0, 1.0], [np.nan, 0, 0]]))
    with pytest.raises(UsageError, match=r"\(N, 3\)"):
        project_contacts(seat_chair(), np.zeros(3))
    assert PROJECTION_RADIUS_M == 0.10  # the paper's rule


def _seated_motion_on_box_chair():
    """sim.capture's seated motion and its box chair (seat and backrest) as a closed mesh in the scene."""
    chair = Chair()
    motion = sitting_motion(20.0, 30.0, seed=1, chair_seat_height_m=chair.seat_height_m)
    d, w, top, th = chair.seat_depth_m, chair.seat_width_m, chair.seat_height_m, chair.seat_thickness_m
    seat = box_mesh([-d / 2, -w / 2, top - th], [d / 2, w / 2, top])
    back = box_mesh([-d / 2 - chair.backrest_thickness_m, -w / 2, top - th], [-d / 2, w / 2, top + chair.backrest_height_m])
    v, f = merge_meshes([seat, back])
    mesh = ChairMesh(v, f, RigidTransform(chair.rotation, chair.translation), name="box chair")
    return motion, mesh


def test_a_body_sitting_on_the_seat_does_not_penetrate_and_one_sunk_10_cm_into_it_does():
    motion, chair = _seated_motion_on_box_chair()
    skeleton = skeleton_from_height(1.75)
    pelvis = chair.to_chair(motion.joints[:, 0])
    seated = (np.abs(pelvis[:, 0]) < 0.2) & (pelvis[:, 2] < chair.bounds[1][2] - 0.3)  # the pelvis over the seat, low
    assert seated.sum() > 30
    resting = capsule_penetration(chair, motion.joints, skeleton)
    # the trunk and legs rest on the seat (the procedural motion lays its hand joints on the chair's
    # surface itself, so the forearms and hands are left out of this check)
    body = [i for i, c in enumerate(CAPSULES) if not any(k in str(c[:2]) for k in ("wrist", "hand"))]
    assert np.percentile(resting.per_capsule_m[seated][:, body].max(axis=1), 95) < 0.005  # touching, not entering
    sunk = capsule_penetration(chair, motion.joints - np.array([0.0, 0.0, 0.10]), skeleton)
    sunk_body = sunk.per_capsule_m[seated][:, body].max(axis=1)
    assert np.median(sunk_body - resting.per_capsule_m[seated][:, body].max(axis=1)) == pytest.approx(0.10, abs=0.02)
    assert sunk.in_penetration[seated].all() and sunk.share > resting.share
    names = {CAPSULES[i][0] for i in sunk.deepest[seated]}
    assert names & {"pelvis", "left_hip", "right_hip"}  # the seat takes the pelvis first


def test_penetration_follows_the_chair_placement_and_the_body_size():
    motion, chair = _seated_motion_on_box_chair()
    moved = replace(chair, placement=RigidTransform(yaw_matrix(np.array([0.7]))[0], np.array([5.0, 5.0, 0.0])))
    far = capsule_penetration(moved, motion.joints)
    assert not far.in_penetration.any() and (far.deepest == -1).all()  # the chair is elsewhere now
    small, tall = capsule_radii(skeleton_from_height(1.5)), capsule_radii(skeleton_from_height(2.0))
    np.testing.assert_allclose(tall / small, 2.0 / 1.5, rtol=0.02)
    with pytest.raises(UsageError, match=r"\(T, 24, 3\)"):
        capsule_penetration(chair, motion.joints[:, :10])


def test_mesh_penetration_is_the_depth_of_the_deepest_vertex_inside_the_chair():
    from synth.contact import mesh_penetration

    chair = seat_chair()
    vertices = np.array([[[0.0, 0.0, 0.60], [0.1, 0.0, 0.50]],  # above the seat: none
                         [[0.0, 0.0, 0.43], [0.0, 0.1, 0.44]],  # 2 cm and 1 cm into the 5 cm seat box
                         [[0.0, 0.0, 0.449], [1.0, 1.0, 1.0]]])  # 1 mm in: below the tolerance
    out = mesh_penetration(chair, vertices)
    np.testing.assert_allclose(out.depth_m, [0.0, 0.02, 0.001], atol=1e-6)
    assert out.in_penetration.tolist() == [False, True, False] and out.deepest.tolist() == [-1, 0, 0]
    with pytest.raises(UsageError, match=r"\(T, V, 3\)"):
        mesh_penetration(chair, np.zeros((2, 3)))
