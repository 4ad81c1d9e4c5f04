"""Procedural chairs (sim.chairs): closed outward meshes of the requested shape, validated parameters,
reproducible draws, and hand contact regions on the surface.

Ground truth: the parameters themselves (seat height, back and armrest heights, sizes) and, for inside
versus outside, each part's own face planes (every part is a convex hexahedron).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import open3d as o3d
import pytest

from core.errors import UsageError
from sim.chairs import (
    CONTACT_SPACING_M,
    LEG_KINDS,
    DRAW_SEAT_HEIGHT_RANGE_M,
    ChairParameters,
    chair_mesh,
    chair_parts,
    contact_regions,
    random_chair_parameters,
)
from synth.chair import ChairMesh

# chairs that between them have every kind of part
VARIANTS = {
    "default": ChairParameters(),
    "armchair": ChairParameters(armrests=True, back_tilt_deg=18.0, seat_width_m=0.56),
    "pedestal": ChairParameters(legs="pedestal", leg_thickness_m=0.08, back_tilt_deg=0.0),
    "block stool": ChairParameters(legs="none", back=False, seat_height_m=0.40),
    "tall stool": ChairParameters(back=False, seat_height_m=0.55, seat_width_m=0.35, seat_depth_m=0.35),
}


def all_chairs():
    return list(VARIANTS.values()) + [random_chair_parameters(seed) for seed in range(12)]


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def inside_convex(v: np.ndarray, f: np.ndarray, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points strictly inside (by more than margin) the convex closed mesh v, f with outward faces."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.all(np.einsum("pfi,fi->pf", points[:, None, :] - a[None], n) < -margin, axis=1)


# ---- the meshes -------------------------------------------------------------------------------------
@pytest.mark.parametrize("params", all_chairs())
def test_every_part_is_closed_consistently_oriented_and_faces_outward(params):
    for name, (v, f) in chair_parts(params).items():
        directed = {(int(f[i, j]), int(f[i, (j + 1) % 3])) for i in range(len(f)) for j in range(3)}
        assert len(directed) == 3 * len(f), f"{name}: an edge is used twice in the same direction"
        assert all((b, a) in directed for a, b in directed), f"{name}: an edge has no opposite (the part is open)"
        lo, hi = v.min(axis=0), v.max(axis=0)
        # a sheared box keeps its volume; the box volume uses the unsheared x extent at the bottom face
        bottom = v[v[:, 2] == lo[2]]
        volume = (bottom[:, 0].max() - bottom[:, 0].min()) * (hi[1] - lo[1]) * (hi[2] - lo[2])
        assert signed_volume(v, f) == pytest.approx(volume, rel=1e-9), f"{name}: faces point inwards"
    v, f = chair_mesh(params)
    assert v.dtype == np.float64 and f.dtype == np.int64 and f.min() == 0 and f.max() == len(v) - 1
    assert v[:, 2].min() == 0.0  # it stands on the floor


@pytest.mark.parametrize("params", list(VARIANTS.values()), ids=list(VARIANTS))
def test_open3d_signed_distance_is_negative_inside_each_part_and_positive_outside(params):
    v, f = chair_mesh(params)
    mesh = ChairMesh(v, f)
    rng = np.random.default_rng(1)
    lo, hi = mesh.bounds
    points = rng.uniform(lo - 0.05, hi + 0.05, (6000, 3))
    # plus points dense inside the parts themselves (the legs and posts are thin)
    for pv, _ in chair_parts(params).values():
        points = np.vstack([points, rng.uniform(pv.min(axis=0), pv.max(axis=0), (150, 3))])
    inside = np.zeros(len(points), bool)
    for pv, pf in chair_parts(params).values():
        inside |= inside_convex(pv, pf, points)
    sd = mesh.signed_distance(points)
    clear = np.abs(sd) > 1e-3  # parity at a face is a float32 coin toss: judge points 1 mm clear of faces
    assert inside[clear].sum() > 500 and (~inside[clear]).sum() > 500
    assert np.array_equal(sd[clear] < 0, inside[clear])


@pytest.mark.parametrize("params", all_chairs())
def test_a_ray_cast_down_at_the_seat_centre_hits_the_seat_top_at_the_seat_height(params):
    v, f = chair_mesh(params)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    start = 2.0
    hit = scene.cast_rays(o3d.core.Tensor(np.array([[0, 0, start, 0, 0, -1]], np.float32)))
    assert abs(start - float(hit["t_hit"].numpy()[0]) - params.seat_height_m) < 1e-3


@pytest.mark.parametrize("tilt", [0.0, 12.0, 30.0])
def test_the_back_lies_behind_the_seat_and_rises_back_height_above_it_sheared_by_its_tilt(tilt):
    p = ChairParameters(back_tilt_deg=tilt, back_height_m=0.5)
    v, _ = chair_parts(p)["back"]
    top = p.seat_height_m
    assert v[:, 2].min() == pytest.approx(top, abs=1e-3) and v[:, 2].max() == pytest.approx(top + 0.5)
    assert v[:, 0].max() <= -0.5 * p.seat_depth_m + p.back_thickness_m + 1e-12  # on the rear edge of the seat
    assert v[:, 0].mean() < -0.5 * p.seat_depth_m * 0.5
    upper = v[v[:, 2] > top + 0.25]
    assert upper[:, 0].min() == pytest.approx(-0.5 * p.seat_depth_m - 0.5 * math.tan(math.radians(tilt)))
    assert np.allclose(sorted(v[:, 1]), sorted(-v[:, 1]))  # across the full width, centred
    assert np.ptp(v[:, 1]) == pytest.approx(p.seat_width_m)


def test_armrests_lie_on_the_left_and_right_at_armrest_height_mirror_images_of_each_other():
    p = ChairParameters(armrests=True, armrest_height_m=0.22, armrest_width_m=0.07, seat_width_m=0.55)
    parts = chair_parts(p)
    left = np.vstack([parts[f"armrest_left_{k}"][0] for k in ("pad", "front_post", "rear_post")])
    right = np.vstack([parts[f"armrest_right_{k}"][0] for k in ("pad", "front_post", "rear_post")])
    assert left[:, 1].min() == pytest.approx(0.55 / 2 - 0.07) and left[:, 1].max() == pytest.approx(0.55 / 2)
    assert right[:, 1].max() < 0.0
    assert np.allclose(np.sort(left * [1, -1, 1], axis=0), np.sort(right, axis=0))
    assert left[:, 2].max() == pytest.approx(p.seat_height_m + 0.22)
    assert left[:, 2].min() == pytest.approx(p.seat_height_m, abs=1e-3)
    back_front = parts["back"][0][:, 0].max()
    assert left[:, 0].min() >= back_front - 1e-12 and left[:, 0].max() == pytest.approx(0.5 * p.seat_depth_m)


@pytest.mark.parametrize("legs", LEG_KINDS)
def test_the_legs_carry_the_seat_from_the_floor_to_within_a_fraction_of_a_millimetre(legs):
    p = ChairParameters(legs=legs, leg_thickness_m=0.06 if legs == "pedestal" else 0.04)
    parts = chair_parts(p)
    seat = parts["seat"][0]
    supports = [v for name, (v, _) in parts.items() if name.startswith(("leg_", "pedestal_"))]
    if legs == "none":
        assert supports == [] and seat[:, 2].min() == 0.0
        return
    assert seat[:, 2].min() == pytest.approx(p.seat_height_m - p.seat_thickness_m)
    assert min(v[:, 2].min() for v in supports) == 0.0
    assert max(v[:, 2].max() for v in supports) == pytest.approx(seat[:, 2].min(), abs=1e-3)
    hw, hd = 0.5 * p.seat_width_m, 0.5 * p.seat_depth_m
    assert all(np.all(np.abs(v[:, 0]) <= hd + 1e-12) and np.all(np.abs(v[:, 1]) <= hw + 1e-12) for v in supports)


# ---- the parameters ---------------------------------------------------------------------------------
BAD_VALUES = [
    ("seat_height_m", 0.30), ("seat_height_m", 0.95), ("seat_height_m", float("nan")),
    ("seat_width_m", 0.10), ("seat_width_m", 2.0), ("seat_depth_m", 0.0), ("seat_depth_m", float("inf")),
    ("seat_thickness_m", -0.05), ("seat_thickness_m", 0.3), ("leg_thickness_m", 0.0), ("leg_thickness_m", 0.5),
    ("back_height_m", 0.01), ("back_height_m", 1.5), ("back_thickness_m", 0.5), ("back_tilt_deg", -5.0),
    ("back_tilt_deg", 45.0), ("armrest_height_m", 0.05), ("armrest_height_m", 0.6), ("armrest_width_m", 0.01),
    ("armrest_width_m", 0.3), ("seat_height_m", "0.45"), ("seat_height_m", True), ("legs", "three"),
    ("back", "yes"), ("armrests", 1),
]


@pytest.mark.parametrize("name,value", BAD_VALUES)
def test_every_parameter_out_of_range_or_of_the_wrong_type_is_refused_in_one_sentence(name, value):
    with pytest.raises(UsageError) as err:
        ChairParameters(**{name: value})
    message = str(err.value)
    assert name in message and "\n" not in message


@pytest.mark.parametrize("changes,words", [
    ({"armrests": True, "armrest_width_m": 0.10, "seat_width_m": 0.45}, "sitter"),
    ({"armrests": True, "armrest_height_m": 0.30, "back_height_m": 0.25}, "lower than the back"),
])
def test_parts_that_cannot_fit_together_are_refused(changes, words):
    with pytest.raises(UsageError, match=words):
        ChairParameters(**changes)


def test_an_armrest_above_a_missing_back_is_fine_and_unused_fields_are_still_checked():
    ChairParameters(back=False, armrests=True, armrest_height_m=0.30, back_height_m=0.25)
    with pytest.raises(UsageError, match="back_tilt_deg"):
        ChairParameters(back=False, back_tilt_deg=60.0)


# ---- drawing chairs ---------------------------------------------------------------------------------
def test_the_same_seed_gives_the_same_chair_and_mesh_and_other_seeds_differ():
    a, b = random_chair_parameters(7), random_chair_parameters(np.random.default_rng(7))
    assert a == b
    (va, fa), (vb, fb) = chair_mesh(a), chair_mesh(b)
    assert np.array_equal(va, vb) and np.array_equal(fa, fb)
    assert len({random_chair_parameters(seed) for seed in range(20)}) == 20


def test_drawing_only_some_chair_kinds_keeps_to_them_and_all_kinds_draw_as_always():
    for seed in range(40):  # every kind: the usual draw, chair for chair
        assert random_chair_parameters(seed, kinds=("stool", "chair", "armchair")) == random_chair_parameters(seed)
    # the behaviour tests' chairs, drawn before kinds existed
    assert random_chair_parameters(1013).kind == "armchair" and round(random_chair_parameters(1013).seat_height_m, 3) == 0.51
    assert random_chair_parameters(1001).kind == "chair" and random_chair_parameters(1003).kind == "stool"
    assert {random_chair_parameters(seed, kinds=("armchair",)).kind for seed in range(40)} == {"armchair"}
    mixed = [random_chair_parameters(seed, kinds=["stool", "chair"]).kind for seed in range(60)]
    assert set(mixed) == {"stool", "chair"} and mixed.count("chair") > mixed.count("stool")  # 2:1 as in the usual draw
    with pytest.raises(UsageError, match="chair kinds"):
        random_chair_parameters(0, kinds=("sofa",))
    with pytest.raises(UsageError, match="chair kinds"):
        random_chair_parameters(0, kinds=())


def test_random_chairs_include_stools_backs_armrests_every_leg_kind_and_seat_heights_across_the_range():
    draws = [random_chair_parameters(seed) for seed in range(300)]
    heights = np.array([p.seat_height_m for p in draws])
    lo, hi = DRAW_SEAT_HEIGHT_RANGE_M
    assert heights.min() >= lo and heights.max() <= hi
    assert heights.min() < lo + 0.02 and heights.max() > hi - 0.02 and abs(np.median(heights) - 0.5 * (lo + hi)) < 0.02
    assert sum(not p.back and not p.armrests for p in draws) > 40  # stools
    assert sum(p.back and not p.armrests for p in draws) > 80
    assert sum(p.back and p.armrests for p in draws) > 40
    assert {p.legs for p in draws} == set(LEG_KINDS)
    # the backrest stays the tallest part (estimate_chair_frame looks for it at the top)
    assert all(p.back_height_m >= p.armrest_height_m + 0.12 for p in draws if p.armrests)


# ---- where a hand goes ------------------------------------------------------------------------------
@pytest.mark.parametrize("params", all_chairs())
def test_contact_regions_lie_on_the_chair_surface_densely_and_on_the_parts_they_name(params):
    regions = contact_regions(params)
    expected = {"seat_front_edge", "seat_top"}
    expected |= {"back_top"} if params.back else set()
    expected |= {"armrest_left_top", "armrest_right_top"} if params.armrests else {"seat_left_edge", "seat_right_edge"}
    assert set(regions) == expected
    mesh = ChairMesh(*chair_mesh(params))
    for name, points in regions.items():
        assert points.ndim == 2 and points.shape[1] == 3 and len(points) >= 4, name
        assert mesh.distance(points).max() < 1e-5, name
        if name != "seat_top":
            assert np.linalg.norm(np.diff(points, axis=0), axis=1).max() <= CONTACT_SPACING_M + 1e-9, name
    top = params.seat_height_m
    assert np.allclose(regions["seat_top"][:, 2], top)
    assert np.allclose(regions["seat_front_edge"][:, 0], 0.5 * params.seat_depth_m)
    if params.back:
        assert np.allclose(regions["back_top"][:, 2], top + params.back_height_m)
        assert np.all(regions["back_top"][:, 0] < 0)
    if params.armrests:
        assert np.all(regions["armrest_left_top"][:, 1] > 0) and np.all(regions["armrest_right_top"][:, 1] < 0)
        assert np.allclose(regions["armrest_left_top"][:, 2], top + params.armrest_height_m)


def test_parameters_are_frozen_and_replace_revalidates():
    p = ChairParameters()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.seat_height_m = 0.5  # type: ignore[misc]
    with pytest.raises(UsageError):
        dataclasses.replace(p, seat_height_m=0.95)
