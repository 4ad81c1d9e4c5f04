"""A chair as the COUCH models see it: a triangle mesh in the chair frame, placed in the scene.

The chair frame: origin on the floor under the seat centre, x forward (the way a seated person
faces), y to the seated person's left, z up; metres. ``placement`` (a fusion.align.RigidTransform)
maps chair-frame points into the scene: x_scene = R x_chair + t. Reading mesh files is ingest's
(ingest.chairs.load_chair_triangles); this module holds the geometry queries the sensors, the
contact projection and the penetration measures share, all through one open3d RaycastingScene
per chair (built on first use).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.errors import InputError, UsageError
from fusion.align import RigidTransform, yaw_matrix
from ingest.chairs import check_chair_vertices

INSIDE_RAYS = 5  # parity votes per point (unanimous: decided; split: the winding number decides)
# Fixed, well spread, not axis-aligned directions (a Fibonacci sphere turned by 0.3 rad): a ray along
# an axis would graze the faces and edges of a box-built chair. Fixed: the same input, the same values.
_k = np.arange(INSIDE_RAYS)
_z = 1.0 - 2.0 * (_k + 0.5) / INSIDE_RAYS
_a = np.pi * (3.0 - np.sqrt(5.0)) * _k + 0.3
INSIDE_DIRECTIONS = np.stack([np.sqrt(1 - _z**2) * np.cos(_a), np.sqrt(1 - _z**2) * np.sin(_a), _z], axis=1)
del _k, _z, _a
WINDING_TERMS = 1 << 20  # (point, triangle) terms per winding-number batch: about 100 MB of temporaries
WELD_DECIMALS = 6  # vertices closer than a micrometre are one vertex when checking the mesh is closed


@dataclass(frozen=True)
class ChairMesh:
    """vertices (V, 3) m in the chair frame, triangles (F, 3) vertex indices; placement chair -> scene."""

    vertices: np.ndarray
    triangles: np.ndarray
    placement: RigidTransform = field(default_factory=RigidTransform.identity)
    name: str = ""
    _scene: list = field(default_factory=list, init=False, repr=False, compare=False)  # the RaycastingScene, lazily

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.triangles)
        where = self.name or "chair mesh"
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
            raise InputError(f"{where}: vertices must be (V >= 3, 3), not {v.shape}")
        check_chair_vertices(v, where)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or f.dtype.kind not in "iu":
            raise InputError(f"{where}: triangles must be (F >= 1, 3) vertex indices, not {f.dtype} {f.shape}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InputError(f"{where}: a triangle names vertex {int(f.max())}, the mesh has {v.shape[0]}")
        if not isinstance(self.placement, RigidTransform):
            raise UsageError(f"placement must be a fusion.align.RigidTransform, not {type(self.placement).__name__}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", f.astype(np.int64))

    # ---- geometry in the chair frame ------------------------------------------------------------
    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min (3,), max (3,)) of the vertices, chair frame."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def _raycasting(self):
        if not self._scene:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                o3d.core.Tensor(self.triangles.astype(np.uint32)))
            self._scene.append(scene)
        return self._scene[0]

    def _query(self, points: np.ndarray):
        import open3d as o3d

        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1] != 3:
            raise UsageError(f"points must be (..., 3), not {p.shape}")
        return p.shape[:-1], o3d.core.Tensor(p.reshape(-1, 3).astype(np.float32))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) chair-frame points -> (...) m to the nearest surface point (unsigned)."""
        shape, q = self._query(points)
        return self._raycasting().compute_distance(q).numpy().astype(np.float64).reshape(shape)

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) chair-frame points -> (...) bool, inside the (closed) mesh. Only points in the
        bounding box can be; each casts INSIDE_RAYS rays and an odd hit count is a vote for inside.
        Unanimous votes decide; split votes are settled by the winding number (inside where |w| > 1/2):
        a ray through two touching parts' coincident faces counts only one of them (open3d's own
        signed distance misplaces points there), so in the box of a seat-backrest-legs chair about 3%
        of the points split, and a majority would misplace 13 in 200,000."""
        import open3d as o3d

        p = np.asarray(points, dtype=np.float64)
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        out = np.zeros(len(p), bool)
        low, high = self.bounds
        boxed = np.flatnonzero(np.all((p >= low) & (p <= high), axis=1))  # outside the box: outside
        if len(boxed):
            origins = np.repeat(p[boxed][None], INSIDE_RAYS, axis=0)  # (K, N, 3)
            directions = np.broadcast_to(INSIDE_DIRECTIONS[:, None, :], origins.shape)
            rays = np.concatenate([origins, directions], axis=2).reshape(-1, 6).astype(np.float32)
            hits = self._raycasting().count_intersections(o3d.core.Tensor(rays)).numpy()
            votes = (hits.reshape(INSIDE_RAYS, -1) % 2).sum(axis=0)
            inside = votes == INSIDE_RAYS
            split = np.flatnonzero((votes > 0) & (votes < INSIDE_RAYS))
            if len(split):
                inside[split] = np.abs(winding_number(self, p[boxed[split]])) > 0.5
            out[boxed] = inside
        return out.reshape(shape)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) -> (...) m, negative inside the mesh (``inside``; meaningful for a closed mesh)."""
        d = self.distance(points)
        return np.where(self.inside(points), -d, d)

    def surface_below(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) chair-frame points -> (...) the height of the first surface straight below each, NaN
        where a ray dropped from the point meets nothing."""
        import open3d as o3d

        p = np.asarray(points, dtype=np.float64)
        shape = p.shape[:-1]
        rays = np.concatenate([p.reshape(-1, 3), np.tile([0.0, 0.0, -1.0], (int(np.prod(shape, dtype=int)), 1))], 1)
        hit = self._raycasting().cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        return np.where(np.isfinite(hit), p.reshape(-1, 3)[:, 2] - hit, np.nan).reshape(shape)

    def closest_points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) -> (..., 3) the nearest surface point of each, chair frame."""
        shape, q = self._query(points)
        found = self._raycasting().compute_closest_points(q)["points"].numpy().astype(np.float64)
        return found.reshape(shape + (3,))

    # ---- the scene ----------------------------------------------------------------------------------
    def to_chair(self, scene_points: np.ndarray) -> np.ndarray:
        """Scene points (..., 3) into the chair frame."""
        return self.placement.inverse().apply(scene_points)

    def to_scene(self, chair_points: np.ndarray) -> np.ndarray:
        """Chair-frame points (..., 3) into the scene."""
        return self.placement.apply(chair_points)


def mesh_is_closed(chair: ChairMesh) -> bool:
    """Whether every edge of the mesh (vertices welded to a micrometre) is shared by an even number of
    triangles: then ray parity tells inside from outside. Box-built chairs (closed parts, touching or
    not) are closed; a scan with holes is not."""
    _, weld = np.unique(np.round(chair.vertices, WELD_DECIMALS), axis=0, return_inverse=True)
    f = weld.reshape(-1)[chair.triangles]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]  # degenerate triangles' collapsed edges
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(counts)) and bool(np.all(counts % 2 == 0))


def winding_number(chair: ChairMesh, points: np.ndarray) -> np.ndarray:
    """(N, 3) chair-frame points -> (N,) generalised winding numbers: the solid angle the mesh's
    triangles span seen from each point over 4 pi (Van Oosterom and Strackee's formula per triangle).
    About 1 inside a closed outward-facing part, 0 outside, 2 where two parts overlap, whatever the
    parts touch: exact where ray parity miscounts rays through coincident faces, but it costs
    N x F triangle terms, so it only settles the points whose parity votes disagree."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    corners = chair.vertices[chair.triangles]  # (F, 3 corners, 3)
    out = np.empty(len(points))
    step = max(1, WINDING_TERMS // len(corners))
    for s in range(0, len(points), step):
        a, b, c = (corners[None, :, k] - points[s:s + step, None] for k in range(3))  # (n, F, 3)
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        # tan(omega / 2) = a . (b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|)
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc + np.einsum("nfi,nfi->nf", b, c) * la
               + np.einsum("nfi,nfi->nf", c, a) * lb)
        out[s:s + step] = np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)
    return out


def box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The closed, outward-facing triangle mesh of an axis-aligned box: (vertices (8, 3), triangles (12, 3))."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    # vertex index = 4 ix + 2 iy + iz; two triangles per face, counter-clockwise seen from outside
    faces = [
        (0, 1, 3), (0, 3, 2),  # x = lo
        (4, 6, 7), (4, 7, 5),  # x = hi
        (0, 4, 5), (0, 5, 1),  # y = lo
        (2, 3, 7), (2, 7, 6),  # y = hi
        (0, 2, 6), (0, 6, 4),  # z = lo
        (1, 5, 7), (1, 7, 3),  # z = hi
    ]
    return corners, np.array(faces, dtype=np.int64)


def merge_meshes(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Several (vertices, triangles) meshes as one (triangle indices offset)."""
    vertices, triangles, offset = [], [], 0
    for v, f in parts:
        vertices.append(np.asarray(v, dtype=np.float64))
        triangles.append(np.asarray(f, dtype=np.int64) + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(triangles)


# ---- a chair frame for a mesh that comes without one ------------------------------------------------
SEAT_SEARCH_RANGE_M = (0.30, 0.70)  # where a seat top can be, above the mesh's lowest point
UPWARD_NORMAL_MIN_Z = 0.9  # a triangle faces up when its unit normal's z is at least this (within ~26 deg)
SEAT_BAND_M = 0.03  # upward area within this of a height counts towards a seat at that height
SEAT_FLAT_M = 0.015  # the seat's triangles lie within this of the band's median height
SEAT_HEIGHT_STEP_M = 0.005  # the heights tried for the seat
MIN_SEAT_AREA_M2 = 0.04  # less upward area than this (20 x 20 cm) is no seat
BACKREST_MIN_RISE_M = 0.10  # a backrest reaches at least this far above the seat top
BACKREST_BAND_M = 0.08  # the backrest is found in this top band of the mesh
BACKREST_MIN_OFFSET_M = 0.05  # ... whose centre lies at least this far from the seat centre
SQUARE_SEAT_RATIO = 1.2  # a seat whose long/short extent ratio (second moments) is below this is round or square


def estimate_chair_frame(vertices: np.ndarray, triangles: np.ndarray) -> tuple[RigidTransform, dict]:
    """The chair frame of a mesh that does not come in it, from its geometry alone.

    Why: scanned or downloaded chairs arrive in their own coordinates; the sensors, the contacts and
    the models want the chair frame (origin on the floor under the seat centre, x forward, y left,
    z up). The mesh must be in metres with z up and the floor at its lowest point; only a yaw and a
    shift are estimated (z stays up). Returns (mesh -> chair frame transform, info).

    The rule:
    1. Seat: among the triangles that face up (unit normal z >= UPWARD_NORMAL_MIN_Z), the height
       between 0.30 and 0.70 m above the lowest point whose band of +-SEAT_BAND_M holds the largest
       area (heights tried every 5 mm, triangles by their centroid's height). The seat's triangles are
       the upward ones within SEAT_FLAT_M of that band's area-weighted median height (so the tops of
       legs under a thin seat, in the band but little area, stay out); the seat height is their
       area-weighted mean height, and the origin is their area-weighted centre projected down to the
       lowest point. Less than MIN_SEAT_AREA_M2 of upward area in any band: InputError.
    2. Facing, from the backrest: a seated person faces away from the back. If the mesh rises at least
       BACKREST_MIN_RISE_M above the seat, the backrest is the geometry in the mesh's top BACKREST_BAND_M
       (the back is a chair's tallest part, above the armrests); when its area-weighted centre lies at
       least BACKREST_MIN_OFFSET_M from the seat centre horizontally, x forward points from that centre
       through the seat centre. info["facing"] = "from backrest".
    3. Otherwise (a stool, a bench, a backless seat with symmetric armrests) the facing is ambiguous:
       if the seat is elongated (ratio of its principal extents >= SQUARE_SEAT_RATIO), x forward is
       across its longer side, as one sits on a bench, with the sign that points towards the mesh's own
       +x (+y on a tie); a round or square seat keeps the mesh's own x axis. info["facing"] says which.

    info: "seat_height_m" (seat top above the lowest point), "facing" ("from backrest" or
    "ambiguous: ..."), "yaw_deg" (the forward direction's angle in the mesh's xy plane), "origin_m"
    (the chair frame's origin in mesh coordinates), "seat_area_m2".
    """
    mesh = ChairMesh(vertices, triangles, name="mesh for the chair frame")
    v, f = mesh.vertices, mesh.triangles
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    area = 0.5 * double_area
    centroid = (a + b + c) / 3.0
    floor = float(v[:, 2].min())
    height = centroid[:, 2] - floor
    normal_z = np.divide(cross[:, 2], double_area, out=np.zeros_like(area), where=double_area > 0)
    upward = normal_z >= UPWARD_NORMAL_MIN_Z

    lo, hi = SEAT_SEARCH_RANGE_M
    candidates = np.arange(lo, hi + 0.5 * SEAT_HEIGHT_STEP_M, SEAT_HEIGHT_STEP_M)
    up_h, up_a = height[upward], area[upward]
    band_area = np.array([up_a[np.abs(up_h - h) <= SEAT_BAND_M].sum() for h in candidates])
    best = int(np.argmax(band_area)) if band_area.size else 0
    if band_area.size == 0 or band_area[best] < MIN_SEAT_AREA_M2:
        found = float(band_area.max()) if band_area.size else 0.0
        raise InputError(f"the mesh has no seat: the most upward-facing area at any height between {lo:.2f} and "
                         f"{hi:.2f} m above its lowest point is {found:.3f} m^2, and a seat needs "
                         f"{MIN_SEAT_AREA_M2} m^2")
    in_band = upward & (np.abs(height - candidates[best]) <= SEAT_BAND_M)
    order = np.argsort(height[in_band])
    cumulative = np.cumsum(area[in_band][order])
    median = height[in_band][order][np.searchsorted(cumulative, 0.5 * cumulative[-1])]
    seat = upward & (np.abs(height - median) <= SEAT_FLAT_M)
    w = area[seat] / area[seat].sum()
    seat_height = float(w @ height[seat])
    centre_xy = w @ centroid[seat, :2]

    facing, forward = None, None
    top = float(v[:, 2].max()) - floor
    if top >= seat_height + BACKREST_MIN_RISE_M:
        band = (height >= top - BACKREST_BAND_M) & (area > 0)
        back_xy = (area[band] / area[band].sum()) @ centroid[band, :2]
        away = centre_xy - back_xy
        if np.linalg.norm(away) >= BACKREST_MIN_OFFSET_M:
            forward, facing = away / np.linalg.norm(away), "from backrest"
    if forward is None:
        # the seat's second moments about its centre: triangle centroids, area weighted (coarse, but
        # only the long axis is needed)
        d = centroid[seat, :2] - centre_xy
        cov = (w[:, None] * d).T @ d + np.einsum("f,fij->ij", w, _triangle_spread(a[seat], b[seat], c[seat]))
        evals, evecs = np.linalg.eigh(cov)  # ascending: evecs[:, 0] is across the longer side
        if evals[1] >= SQUARE_SEAT_RATIO ** 2 * max(evals[0], 1e-12):
            forward = evecs[:, 0]
            if forward[0] < -1e-9 or (abs(forward[0]) <= 1e-9 and forward[1] < 0):
                forward = -forward
            facing = ("ambiguous: no backrest; x forward across the seat's longer side (as on a bench), "
                      "pointing towards the mesh's own +x")
        else:
            forward = np.array([1.0, 0.0])
            facing = "ambiguous: no backrest and a round or square seat; kept the mesh's own x axis"

    yaw = float(np.arctan2(forward[1], forward[0]))
    origin = np.array([centre_xy[0], centre_xy[1], floor])
    rotation = yaw_matrix(-yaw)
    transform = RigidTransform(rotation, -rotation @ origin)
    info = {"seat_height_m": seat_height, "facing": facing, "yaw_deg": float(np.degrees(yaw)),
            "origin_m": origin.tolist(), "seat_area_m2": float(area[seat].sum())}
    return transform, info


def _triangle_spread(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(F, 2, 2) each triangle's own xy second moment about its centroid (per unit area): a large
    triangle spreads its area, so a seat of two triangles still has the seat's shape."""
    g = (a + b + c)[:, :2] / 3.0
    out = np.zeros((len(a), 2, 2))
    for p in (a, b, c):
        e = p[:, :2] - g
        out += np.einsum("fi,fj->fij", e, e)
    return out / 12.0
