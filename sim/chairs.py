"""Procedural chairs: parametric chairs as closed triangle meshes in the chair frame.

Why: the COUCH models learn from 20 scanned chairs; the project generates as many plausible chairs
as it wants (seat heights, backs, armrests, stools) so the sensors, the contact proposals and the
generated motions can be exercised and trained without the dataset's scans.

The chair frame (as synth.chair): origin on the floor under the seat centre, x forward (the way a
seated person faces), y to the seated person's left, z up; metres. ``seat_height_m`` is the height
of the seat's top surface above the floor.

Every chair is a union of convex hexahedra (boxes, and a backrest sheared backwards by its tilt),
each a closed mesh whose triangles are counter-clockwise seen from outside (outward normals), so a
signed distance (open3d's RaycastingScene) is negative inside each part. Parts never overlap and do
not quite touch: where one stands on another (a leg under the seat, the backrest and the armrest
posts on it, a pad on its posts) PART_GAP_M (0.1 mm) separates them. Why: open3d decides inside
from outside by counting a ray's crossings and counts two hits at the same distance as one, so two
coincident faces would flip the parity and make points of the chair read as outside; 0.1 mm is far
below any contact tolerance (COUCH's is 5 cm). The seat's top is exactly at seat_height_m.
The meshes come back as plain (vertices (V, 3), triangles (F, 3)) arrays; synth.chair.ChairMesh
wraps them for geometry queries (sim does not import synth: the layers are siblings).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from core.conventions import DEG
from core.errors import UsageError

# four corner legs; a central column on a base plate; a solid block from the floor to the seat top
LEG_KINDS = ("four", "pedestal", "none")

# Ranges every ChairParameters must respect (m, degrees for the tilt). Seat heights up to 0.90 m take bar
# stools (the CMU clips' high stool stands 0.80 m); the random draws keep to DRAW_SEAT_HEIGHT_RANGE_M,
# ordinary dining and office chairs and low stools (issue 11's range).
SEAT_HEIGHT_RANGE_M = (0.38, 0.90)
DRAW_SEAT_HEIGHT_RANGE_M = (0.38, 0.55)
SEAT_WIDTH_RANGE_M = (0.30, 0.80)
SEAT_DEPTH_RANGE_M = (0.30, 0.70)
SEAT_THICKNESS_RANGE_M = (0.02, 0.12)
LEG_THICKNESS_RANGE_M = (0.015, 0.12)
BACK_HEIGHT_RANGE_M = (0.10, 0.90)  # above the seat top
BACK_THICKNESS_RANGE_M = (0.015, 0.10)
BACK_TILT_RANGE_DEG = (0.0, 30.0)  # backwards from vertical
ARMREST_HEIGHT_RANGE_M = (0.10, 0.40)  # above the seat top
ARMREST_WIDTH_RANGE_M = (0.03, 0.15)
MIN_SITTING_WIDTH_M = 0.30  # the room a sitter needs between the armrests

PEDESTAL_BASE_THICKNESS_M = 0.03  # the pedestal's base plate
PEDESTAL_BASE_SHARE = 0.8  # the base plate's side as a share of the seat's smaller side
ARMREST_PAD_THICKNESS_M = 0.03  # the horizontal pad a forearm rests on
ARMREST_POST_DEPTH_M = 0.04  # each armrest stands on two posts (front, rear) of this depth along x
CONTACT_SPACING_M = 0.02  # spacing of the points of contact_regions
PART_GAP_M = 1e-4  # between parts that stand on each other (see the module docstring)

Mesh = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class ChairParameters:
    """One parametric chair (metres; the tilt in degrees). Validated on construction (UsageError).

    seat: a box of seat_width_m (along y) x seat_depth_m (along x) x seat_thickness_m whose top is
    at seat_height_m. legs: "four" corner legs of square section leg_thickness_m, flush with the seat's
    corners; "pedestal" a central square column of side leg_thickness_m on a square base plate; "none"
    a solid block from the floor to the seat top (seat_thickness_m is then unused). back: a slab of
    back_thickness_m (horizontal) across the seat's full width, standing on the seat's rear edge and
    rising back_height_m above the seat top, sheared backwards by back_tilt_deg (its top face stays
    horizontal). armrests: on each side of the seat, a pad armrest_width_m wide whose top is
    armrest_height_m above the seat top, on a front and a rear post, from the backrest (or the seat's
    rear edge) to the seat's front edge. The back and armrest fields are validated even when unused.
    The ranges alone keep four legs apart and a pedestal column narrower than its base plate.
    """

    seat_height_m: float = 0.45
    seat_width_m: float = 0.48
    seat_depth_m: float = 0.45
    seat_thickness_m: float = 0.05
    legs: str = "four"
    leg_thickness_m: float = 0.04
    back: bool = True
    back_height_m: float = 0.40
    back_thickness_m: float = 0.04
    back_tilt_deg: float = 10.0
    armrests: bool = False
    armrest_height_m: float = 0.20
    armrest_width_m: float = 0.06

    @property
    def kind(self) -> str:
        """armchair (armrests), chair (a back, no armrests) or stool (neither): CHAIR_KINDS' names."""
        return "armchair" if self.armrests else "chair" if self.back else "stool"

    def __post_init__(self) -> None:
        if self.legs not in LEG_KINDS:
            raise UsageError(f"legs must be one of {', '.join(LEG_KINDS)}, not {self.legs!r}")
        for name in ("back", "armrests"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise UsageError(f"{name} must be True or False, not {getattr(self, name)!r}")
        for f in fields(self):
            if f.name in ("legs", "back", "armrests"):
                continue
            value = getattr(self, f.name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise UsageError(f"{f.name} must be a number, not {value!r}")
            object.__setattr__(self, f.name, float(value))
        _check_range("seat_height_m", self.seat_height_m, SEAT_HEIGHT_RANGE_M)
        _check_range("seat_width_m", self.seat_width_m, SEAT_WIDTH_RANGE_M)
        _check_range("seat_depth_m", self.seat_depth_m, SEAT_DEPTH_RANGE_M)
        _check_range("seat_thickness_m", self.seat_thickness_m, SEAT_THICKNESS_RANGE_M)
        _check_range("leg_thickness_m", self.leg_thickness_m, LEG_THICKNESS_RANGE_M)
        _check_range("back_height_m", self.back_height_m, BACK_HEIGHT_RANGE_M)
        _check_range("back_thickness_m", self.back_thickness_m, BACK_THICKNESS_RANGE_M)
        _check_range("back_tilt_deg", self.back_tilt_deg, BACK_TILT_RANGE_DEG)
        _check_range("armrest_height_m", self.armrest_height_m, ARMREST_HEIGHT_RANGE_M)
        _check_range("armrest_width_m", self.armrest_width_m, ARMREST_WIDTH_RANGE_M)
        if self.armrests:
            room = self.seat_width_m - 2.0 * self.armrest_width_m
            if room < MIN_SITTING_WIDTH_M:
                raise UsageError(f"armrests {self.armrest_width_m:.3f} m wide leave {room:.3f} m between them on a "
                                 f"{self.seat_width_m:.3f} m seat, and a sitter needs {MIN_SITTING_WIDTH_M:.2f} m")
            if self.back and self.armrest_height_m >= self.back_height_m:
                raise UsageError(f"armrests {self.armrest_height_m:.3f} m above the seat reach the backrest's top "
                                 f"({self.back_height_m:.3f} m): an armrest must be lower than the back")

    @property
    def seat_bottom_m(self) -> float:
        """Height of the seat's underside (0 for legs="none": the seat block reaches the floor)."""
        return 0.0 if self.legs == "none" else self.seat_height_m - self.seat_thickness_m

    @property
    def back_shear(self) -> float:
        """Backwards x shift of the backrest per metre of height above the seat (tan of the tilt)."""
        return math.tan(self.back_tilt_deg * DEG)

    @property
    def armrest_rear_x_m(self) -> float:
        """x of the armrests' rear end: PART_GAP_M in front of the backrest's front face at the seat, or the
        seat's rear edge without a back."""
        return -0.5 * self.seat_depth_m + (self.back_thickness_m + PART_GAP_M if self.back else 0.0)


def _check_range(name: str, value: float, bounds: tuple[float, float]) -> None:
    lo, hi = bounds
    if not (math.isfinite(value) and lo <= value <= hi):
        raise UsageError(f"{name} must be between {lo:g} and {hi:g}, not {value!r}")


# ---- drawing chairs -------------------------------------------------------------------------------
CHAIR_KIND_SHARES = {"stool": 0.25, "chair": 0.50, "armchair": 0.25}  # random_chair_parameters' draw
CHAIR_KINDS = tuple(CHAIR_KIND_SHARES)


def chair_kind_shares(kinds=CHAIR_KINDS) -> np.ndarray:
    """(3,) the draw's shares of stool, chair, armchair with only ``kinds`` kept, renormalised."""
    chosen = tuple(kinds)
    unknown = [k for k in chosen if k not in CHAIR_KIND_SHARES]
    if unknown or not chosen:
        raise UsageError(f"chair kinds must be some of {', '.join(CHAIR_KINDS)}, not {', '.join(chosen) or 'none'}")
    shares = np.array([CHAIR_KIND_SHARES[k] if k in chosen else 0.0 for k in CHAIR_KINDS])
    return shares / shares.sum()


def random_chair_parameters(rng: np.random.Generator | int | None = None, *,
                            kinds=CHAIR_KINDS) -> ChairParameters:
    """A plausible chair drawn from ``rng`` (a numpy Generator, or a seed for one): the same seed gives
    the same chair.

    Seat height uniform in 0.38-0.55 m. A quarter of the draws are stools (no back, no armrests); the
    others have a back, and a third of those have armrests as well (CHAIR_KIND_SHARES); ``kinds``
    keeps only some of the three, in the same proportions between them (every kind: the draw as it
    always was, chair for chair). Legs: four (70 %), a pedestal (15 %) or a solid block to the floor
    (15 %). The armrests always stay at least 0.12 m below the back's top, so the backrest is the
    chair's tallest part (synth.chair.estimate_chair_frame finds it there).
    """
    shares = chair_kind_shares(kinds)
    rng = np.random.default_rng(rng)
    u = rng.uniform
    kind = CHAIR_KINDS[int(rng.choice(len(CHAIR_KINDS), p=shares))]
    back, armrests = kind != "stool", kind == "armchair"  # what ChairParameters.kind reads back
    legs = LEG_KINDS[int(rng.choice(3, p=[0.70, 0.15, 0.15]))]
    seat_width = u(0.46, 0.62) if armrests else u(0.36, 0.58)
    seat_depth = u(0.36, 0.55)
    leg_thickness = u(0.05, 0.10) if legs == "pedestal" else u(0.025, 0.05)
    armrest_height = u(0.15, 0.25)
    armrest_width = u(0.04, min(0.08, 0.5 * (seat_width - MIN_SITTING_WIDTH_M) - 0.01) if armrests else 0.08)
    back_height = u(max(0.25, armrest_height + 0.12), 0.60)
    return ChairParameters(
        seat_height_m=u(*DRAW_SEAT_HEIGHT_RANGE_M), seat_width_m=seat_width, seat_depth_m=seat_depth,
        seat_thickness_m=u(0.03, 0.08), legs=legs, leg_thickness_m=leg_thickness,
        back=back, back_height_m=back_height, back_thickness_m=u(0.025, 0.06), back_tilt_deg=u(0.0, 20.0),
        armrests=armrests, armrest_height_m=armrest_height, armrest_width_m=armrest_width,
    )


# ---- the mesh -------------------------------------------------------------------------------------
# A hexahedron's 8 corners are indexed 4 ix + 2 iy + iz (ix, iy, iz in {0, 1}: the low or high end along
# x, y, z); two triangles per face, counter-clockwise seen from outside for any hexahedron with the
# orientation of an axis-aligned box (a box, or a box sheared along x by z).
_HEX_TRIANGLES = np.array([
    (0, 1, 3), (0, 3, 2),  # x low
    (4, 6, 7), (4, 7, 5),  # x high
    (0, 4, 5), (0, 5, 1),  # y low
    (2, 3, 7), (2, 7, 6),  # y high
    (0, 2, 6), (0, 6, 4),  # z low
    (1, 5, 7), (1, 7, 3),  # z high
], dtype=np.int64)


def _box(lo, hi, shear_x_per_z: float = 0.0, shear_base_z: float = 0.0) -> Mesh:
    """The closed, outward-facing mesh of the box lo..hi, optionally sheared: each corner's x moves by
    -shear_x_per_z (z - shear_base_z), which keeps the top and bottom faces horizontal."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    corners[:, 0] -= shear_x_per_z * (corners[:, 2] - shear_base_z)
    return corners, _HEX_TRIANGLES.copy()


def chair_parts(params: ChairParameters) -> dict[str, Mesh]:
    """The chair's parts by name, each a closed outward-facing hexahedron mesh in the chair frame,
    disjoint (PART_GAP_M between parts that stand on each other).

    Names: "seat"; "leg_front_left", "leg_front_right", "leg_rear_left", "leg_rear_right" (four legs) or
    "pedestal_base", "pedestal_column" (pedestal); "back"; "armrest_<side>_pad", "armrest_<side>_front_post",
    "armrest_<side>_rear_post" for side in left (+y), right (-y).
    """
    p = params
    hw, hd, top = 0.5 * p.seat_width_m, 0.5 * p.seat_depth_m, p.seat_height_m
    g = PART_GAP_M
    parts: dict[str, Mesh] = {"seat": _box((-hd, -hw, p.seat_bottom_m), (hd, hw, top))}
    if p.legs == "four":
        t, below = p.leg_thickness_m, p.seat_bottom_m - g
        for fore, x in (("front", hd - t), ("rear", -hd)):
            for side, y in (("left", hw - t), ("right", -hw)):
                parts[f"leg_{fore}_{side}"] = _box((x, y, 0.0), (x + t, y + t, below))
    elif p.legs == "pedestal":
        b, c = 0.5 * PEDESTAL_BASE_SHARE * min(p.seat_width_m, p.seat_depth_m), 0.5 * p.leg_thickness_m
        parts["pedestal_base"] = _box((-b, -b, 0.0), (b, b, PEDESTAL_BASE_THICKNESS_M))
        parts["pedestal_column"] = _box((-c, -c, PEDESTAL_BASE_THICKNESS_M + g), (c, c, p.seat_bottom_m - g))
    if p.back:
        parts["back"] = _box((-hd, -hw, top + g), (-hd + p.back_thickness_m, hw, top + p.back_height_m),
                             shear_x_per_z=p.back_shear, shear_base_z=top)
    if p.armrests:
        rear, front = p.armrest_rear_x_m, hd
        pad_top = top + p.armrest_height_m
        pad_bottom = pad_top - ARMREST_PAD_THICKNESS_M
        for side, y0 in (("left", hw - p.armrest_width_m), ("right", -hw)):
            y1 = y0 + p.armrest_width_m
            parts[f"armrest_{side}_pad"] = _box((rear, y0, pad_bottom), (front, y1, pad_top))
            parts[f"armrest_{side}_front_post"] = _box((front - ARMREST_POST_DEPTH_M, y0, top + g),
                                                       (front, y1, pad_bottom - g))
            parts[f"armrest_{side}_rear_post"] = _box((rear, y0, top + g),
                                                      (rear + ARMREST_POST_DEPTH_M, y1, pad_bottom - g))
    return parts


def chair_mesh(params: ChairParameters) -> Mesh:
    """The whole chair as one mesh: (vertices (V, 3) float64 m, triangles (F, 3) int64), chair frame.

    The parts of chair_parts, in that order, each closed and outward-facing, PART_GAP_M apart where they meet.
    """
    vertices, triangles, offset = [], [], 0
    for v, f in chair_parts(params).values():
        vertices.append(v)
        triangles.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(triangles)


# ---- where a hand goes ----------------------------------------------------------------------------
def _segment(a, b, spacing: float = CONTACT_SPACING_M) -> np.ndarray:
    """Points from a to b (both included), at most ``spacing`` apart."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(2, math.ceil(float(np.linalg.norm(b - a)) / spacing) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def contact_regions(params: ChairParameters) -> dict[str, np.ndarray]:
    """The surfaces a hand touches when sitting down, seated or getting up, as (N, 3) points on the
    mesh's surface in the chair frame, at most CONTACT_SPACING_M apart.

    Why: the generated motions of later issues need hand targets on the chair (COUCH's contacts are
    hands on the chair). Regions, where the chair has the part:
    - "seat_front_edge": the seat top's front edge, the full width (between the armrests if any).
    - "seat_left_edge", "seat_right_edge": the seat top's side edges (only without armrests, which cover them).
    - "seat_top": a grid over the free seat top (inside the backrest and the armrests), 3 cm from its edges.
    - "back_top": the backrest top face's centre line, across the chair.
    - "armrest_left_top", "armrest_right_top": each pad's top centre line, from rear to front.
    """
    p = params
    hw, hd, top = 0.5 * p.seat_width_m, 0.5 * p.seat_depth_m, p.seat_height_m
    inner = hw - (p.armrest_width_m if p.armrests else 0.0)  # |y| of the free seat's sides
    rear = p.armrest_rear_x_m
    regions = {"seat_front_edge": _segment((hd, -inner, top), (hd, inner, top))}
    if not p.armrests:
        regions["seat_left_edge"] = _segment((rear, hw, top), (hd, hw, top))
        regions["seat_right_edge"] = _segment((rear, -hw, top), (hd, -hw, top))
    margin = 0.03
    xs = _segment((rear + margin, 0, 0), (hd - margin, 0, 0))[:, 0]
    ys = _segment((0, -inner + margin, 0), (0, inner - margin, 0))[:, 1]
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    regions["seat_top"] = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], axis=1)
    if p.back:
        z = top + p.back_height_m
        x = -hd + 0.5 * p.back_thickness_m - p.back_shear * p.back_height_m
        regions["back_top"] = _segment((x, -hw, z), (x, hw, z))
    if p.armrests:
        z = top + p.armrest_height_m
        for side, sign in (("left", 1.0), ("right", -1.0)):
            y = sign * (hw - 0.5 * p.armrest_width_m)
            regions[f"armrest_{side}_top"] = _segment((rear, y, z), (hd, y, z))
    return regions
