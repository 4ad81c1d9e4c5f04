"""The two chair sensors the COUCH networks read: the interaction voxels I and the environment cylinder E.

PoseNet sees the chair twice: as I, the chair's shape in its own frame seen from the character (where
each part of the chair is relative to the root), and as E, what occupies the space around the
character (what the next steps would run into). ContactNet sees I with the voxel centres in the chair
frame (the chair's shape alone, independent of where the character stands). Both follow the published
COUCH / SAMP / NSM runtime (docs/couch.md, "What the inputs are" and "What the published COUCH code
does"); the choices where that code leaves room are stated here.

Frames. The chair frame is synth.chair's (origin on the floor under the seat centre, x forward, y left,
z up); ``chair.placement`` maps it into the scene. The root frame is the character's: origin at the
root (the pelvis projected on the ground), x the facing direction, z up. A root is given in the scene
as a position (3,) and either a rotation (3, 3) (root axes -> scene, x_scene = R x_root + p) or a yaw
(rad, about the scene's z: facing (cos yaw, sin yaw, 0)); T frames as (T, 3) with (T, 3, 3) or (T,).

Occupancy of a sample point: 1 - d / r clipped to [0, 1], d the distance from the point to the chair
and r the sample's reach (the longest voxel edge for I, the sphere radius for E). Inside a closed
chair d = 0 (occupancy 1): the published code asks Unity for the closest point of a collider, which
is the point itself inside one, so a solid seat reads as full, not as a hollow shell. Inside is
decided by ray parity over ``INSIDE_RAYS`` fixed directions, the winding number settling split votes
(open3d's one-ray sign flips where two parts of a box-built chair touch, e.g. a backrest standing on
the seat: ``chair_distance``); a mesh that is not closed (an open scan) has no inside, and its d is
the unsigned distance to the surface (``solid`` says which applies). The floor is not an obstacle:
only the chair mesh is sensed.

Value layouts (what the networks read, float32):
- I, ``InteractionSensor.sense``: cells**3 voxels in index order i = (ix * n + iy) * n + iz (x slowest,
  z fastest, along the chair frame's axes from its low corner), and per voxel 4 values: the voxel
  centre x, y, z (m, root frame or chair frame), then its occupancy: value[4 i + k]. 8**3 x 4 = 2,048.
- E, ``EnvironmentSensor.sense``: one occupancy per point, ordered layer (bottom first), then ring
  (inner first), then angle (counter-clockwise seen from above, starting at the facing direction).
  9 layers x 226 points = 2,034.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InputError, UsageError
from fusion.align import yaw_matrix
from synth.chair import ChairMesh, mesh_is_closed

# ---- published sizes (docs/couch.md, "What the published COUCH code does") -------------------------
INTERACTION_CELLS = 8  # voxels per axis (SAMP and COUCH: 8 x 8 x 8)
INTERACTION_VALUES_PER_CELL = 4  # x, y, z, occupancy
INTERACTION_SIZE = 2048  # PoseNet's and ContactNet's I: 512 x 4
ENVIRONMENT_RADIUS_M = 2.0  # the cylinder's outer ring
ENVIRONMENT_RINGS = 9  # rings at 0, 0.25, ..., 2 m (the centre ring holds no point)
ENVIRONMENT_HEIGHT_M = 2.0  # top layer
ENVIRONMENT_LAYERS = 9  # layers at 0, 0.25, ..., 2 m
ENVIRONMENT_SIZE = 2034  # PoseNet's E: 9 layers x 226 points
RELATIVE_TO = ("root", "chair")

ROTATION_TOLERANCE = 1e-4  # |R^T R - I| and |det R - 1| above this: not a rotation
FRAME_CHUNK = 1024  # frames culled at once: the (frames, points) distance table stays about 16 MB


# ---- settings -------------------------------------------------------------------------------------------
def _positive_int(name: str, value, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise UsageError(f"{name} must be an integer of at least {least}, not {value!r}")
    return int(value)


def _positive_float(name: str, value, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{name} must be a number of metres, not {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise UsageError(f"{name} must be a finite {'non-negative' if allow_zero else 'positive'} "
                         f"number of metres, not {value!r}")
    return v


def _solid_option(value) -> bool | None:
    if value is not None and not isinstance(value, bool):
        raise UsageError(f"solid must be True, False or None (decided by whether the mesh is closed), not {value!r}")
    return value


@dataclass(frozen=True)
class InteractionSettings:
    """The voxel grid of I. ``cube_size_m`` None (the published default): the grid spans the chair
    frame's bounding box of the vertices, so every chair fills its 8 x 8 x 8 cells whatever its size
    and the cells are boxes; a number: a cube of that side (m) centred on the bounding box's centre,
    cubic cells of the same size for every chair (the chair's size then shows in the occupancies).
    ``solid``: None decides by whether the mesh is closed; True / False force it."""

    cells: int = INTERACTION_CELLS
    cube_size_m: float | None = None
    solid: bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "cells", _positive_int("cells", self.cells, 1))
        if self.cube_size_m is not None:
            object.__setattr__(self, "cube_size_m", _positive_float("cube_size_m", self.cube_size_m))
        _solid_option(self.solid)

    @property
    def voxel_count(self) -> int:
        return self.cells ** 3

    @property
    def size(self) -> int:
        """Values per frame: voxels x (x, y, z, occupancy); 2,048 by default."""
        return self.voxel_count * INTERACTION_VALUES_PER_CELL


@dataclass(frozen=True)
class EnvironmentSettings:
    """The sample cylinder of E, in the root frame.

    ``rings`` rings at radii k * s, s = radius_m / (rings - 1), k = 0 ... rings - 1; ring k holds
    round(2 pi k) points (its circumference 2 pi k s over the spacing s: neighbours on a ring are as
    far apart as neighbouring rings), so the centre ring holds none and the published 9 rings hold
    0, 6, 13, 19, 25, 31, 38, 44, 50 = 226 points. ``layers`` copies of that disc at heights
    j * height_m / (layers - 1) above the root (on the ground; a single layer sits at 0), 9 x 226 =
    2,034; the published layers are as far apart as the rings (0.25 m). Each point is a sphere
    of ``sphere_radius_m``; None: s * sqrt(2) / 2 (the published "overlap" radius, half the diagonal
    of an s x s square, 0.177 m at s = 0.25 m, so neighbouring spheres cover the gaps between them)."""

    radius_m: float = ENVIRONMENT_RADIUS_M
    rings: int = ENVIRONMENT_RINGS
    height_m: float = ENVIRONMENT_HEIGHT_M
    layers: int = ENVIRONMENT_LAYERS
    sphere_radius_m: float | None = None
    solid: bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius_m", _positive_float("radius_m", self.radius_m))
        object.__setattr__(self, "rings", _positive_int("rings", self.rings, 2))
        object.__setattr__(self, "layers", _positive_int("layers", self.layers, 1))
        object.__setattr__(self, "height_m", _positive_float("height_m", self.height_m, allow_zero=self.layers == 1))
        if self.sphere_radius_m is not None:
            object.__setattr__(self, "sphere_radius_m", _positive_float("sphere_radius_m", self.sphere_radius_m))
        _solid_option(self.solid)

    @property
    def ring_spacing_m(self) -> float:
        return self.radius_m / (self.rings - 1)

    @property
    def layer_spacing_m(self) -> float:
        return self.height_m / (self.layers - 1) if self.layers > 1 else 0.0

    @property
    def ring_counts(self) -> tuple[int, ...]:
        """Points on each ring, centre first: round(2 pi k)."""
        return tuple(int(np.floor(2.0 * np.pi * k + 0.5)) for k in range(self.rings))

    @property
    def points_per_layer(self) -> int:
        return sum(self.ring_counts)

    @property
    def size(self) -> int:
        """Values per frame (one occupancy per point); 2,034 by default."""
        return self.layers * self.points_per_layer

    @property
    def reach_m(self) -> float:
        """The sphere radius: a point farther than this from the chair stores 0."""
        return self.sphere_radius_m if self.sphere_radius_m is not None else self.ring_spacing_m * np.sqrt(2.0) / 2.0


assert InteractionSettings().size == INTERACTION_SIZE, "the published interaction sensor has 2,048 values"
assert EnvironmentSettings().ring_counts == (0, 6, 13, 19, 25, 31, 38, 44, 50), "the published ring counts"
assert EnvironmentSettings().size == ENVIRONMENT_SIZE, "the published environment sensor has 2,034 values"


# ---- roots ----------------------------------------------------------------------------------------------
def root_frames(root_position, root_rotation=None, *, root_yaw=None) -> tuple[np.ndarray, np.ndarray, bool]:
    """A root or T roots in the scene -> (positions (T, 3), rotations (T, 3, 3) root -> scene, single).

    ``root_position`` (3,) or (T, 3) m; exactly one of ``root_rotation`` (3, 3) or (T, 3, 3) and
    ``root_yaw`` () or (T,) rad. One frame and T frames broadcast; ``single`` is True when every input
    was one frame (the sensors then return one row, 1-D). Shapes and a matrix that is no rotation are
    the caller's fault (UsageError); a NaN or infinite root is the data's (InputError, naming the frame).
    """
    if (root_rotation is None) == (root_yaw is None):
        raise UsageError("give the root's facing as exactly one of root_rotation (3, 3) and root_yaw (rad)")
    try:
        p = np.asarray(root_position, dtype=np.float64)
        r = np.asarray(root_rotation if root_yaw is None else root_yaw, dtype=np.float64)
    except (TypeError, ValueError):
        raise UsageError("the root position and rotation must be numeric arrays") from None
    if p.ndim not in (1, 2) or p.shape[-1] != 3:
        raise UsageError(f"root_position must be (3,) or (T, 3) metres, not {p.shape}")
    if root_yaw is None:
        if r.ndim not in (2, 3) or r.shape[-2:] != (3, 3):
            raise UsageError(f"root_rotation must be (3, 3) or (T, 3, 3), not {r.shape}")
        single_r = r.ndim == 2
    else:
        if r.ndim > 1:
            raise UsageError(f"root_yaw must be a number or (T,) radians, not {r.shape}")
        single_r = r.ndim == 0
    single_p = p.ndim == 1
    p = p.reshape(-1, 3)
    r = r.reshape((-1, 3, 3) if root_yaw is None else (-1,))
    if len(p) != len(r) and len(p) != 1 and len(r) != 1:
        raise UsageError(f"root_position has {len(p)} frames and the root's facing {len(r)}: they must match")
    if len(p) == 0 or len(r) == 0:
        raise UsageError("the root has no frames: give at least one")
    for name, values in (("root_position", p), ("root_rotation" if root_yaw is None else "root_yaw", r)):
        bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
        if bad.any():
            raise InputError(f"{name} of frame {int(np.argmax(bad))} is not finite ({int(bad.sum())} such frames)")
    if root_yaw is not None:
        r = yaw_matrix(r)
    else:
        off = np.abs(np.einsum("tji,tjk->tik", r, r) - np.eye(3)).max(axis=(1, 2))
        off = np.maximum(off, np.abs(np.linalg.det(r) - 1.0))
        if (off > ROTATION_TOLERANCE).any():
            worst = int(np.argmax(off))
            raise UsageError(f"root_rotation of frame {worst} is not a rotation (R^T R - I or det R - 1 is "
                             f"{off[worst]:.3g} off, the limit {ROTATION_TOLERANCE:g})")
    t = max(len(p), len(r))
    return np.broadcast_to(p, (t, 3)), np.broadcast_to(r, (t, 3, 3)), single_p and single_r


# ---- the chair's occupancy ------------------------------------------------------------------------------
def _chair(chair) -> ChairMesh:
    if not isinstance(chair, ChairMesh):
        raise UsageError(f"the chair must be a synth.chair.ChairMesh, not {type(chair).__name__}")
    return chair


def chair_distance(chair: ChairMesh, points: np.ndarray, solid: bool) -> np.ndarray:
    """(N, 3) chair-frame points -> (N,) m to the chair: the unsigned distance to its surface, set to 0
    inside when ``solid`` (synth.chair.ChairMesh.inside: ray parity, the winding number settling
    split votes), as Unity's closest-point query reads a point inside a collider."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = chair.distance(points)
    if solid and len(points):
        d[chair.inside(points)] = 0.0
    return d


def _occupancy(distance: np.ndarray, reach: float) -> np.ndarray:
    return np.clip(1.0 - distance / reach, 0.0, 1.0)


# ---- I: the interaction voxels --------------------------------------------------------------------------
class InteractionSensor:
    """I for one chair: its voxel grid and their occupancies, computed once (the chair is static in a
    session), and per frame only the voxel centres seen from the root.

    Attributes: ``centres`` (N, 3) voxel centres in the chair frame (layout order), ``cell_m`` (3,) the
    voxel edges, ``reach_m`` the longest edge (r), ``occupancy`` (N,) 1 - d / r, ``solid`` whether
    inside counts as d = 0. The published code also zeroes a cell that no collider overlaps; here a
    cell whose centre lies within r of the chair but does not touch it keeps its small positive value
    (1 - d / r clipped at 0, as docs/couch.md states it), which varies smoothly with the shape.
    """

    def __init__(self, chair: ChairMesh, settings: InteractionSettings | None = None) -> None:
        self.chair = _chair(chair)
        self.settings = InteractionSettings() if settings is None else settings
        if not isinstance(self.settings, InteractionSettings):
            raise UsageError(f"settings must be InteractionSettings, not {type(self.settings).__name__}")
        n = self.settings.cells
        lo, hi = chair.bounds
        if self.settings.cube_size_m is not None:
            half = self.settings.cube_size_m / 2.0
            lo, hi = (lo + hi) / 2.0 - half, (lo + hi) / 2.0 + half
        self.low_m, self.high_m = lo, hi
        self.cell_m = (hi - lo) / n
        self.reach_m = float(self.cell_m.max())
        if self.reach_m <= 0.0:
            raise InputError(f"{chair.name or 'chair mesh'}: its bounding box is a single point, a voxel grid over it is empty")
        axes = [lo[k] + (np.arange(n) + 0.5) * self.cell_m[k] for k in range(3)]
        self.centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)  # i = (ix n + iy) n + iz
        self.solid = mesh_is_closed(chair) if self.settings.solid is None else self.settings.solid
        self.occupancy = _occupancy(chair_distance(chair, self.centres, self.solid), self.reach_m)
        self._centres_scene = chair.to_scene(self.centres)

    @property
    def size(self) -> int:
        return self.settings.size

    def sense(self, root_position=None, root_rotation=None, *, root_yaw=None, relative_to: str = "root") -> np.ndarray:
        """The interaction values: (size,) for one root, (T, size) for T (layout in the module docstring).

        ``relative_to="root"`` (PoseNet): centres in each frame's root frame, R^T (c_scene - p).
        ``relative_to="chair"`` (ContactNet): centres in the chair frame; the root is then optional
        (without it one row; with T roots the same row T times, so frames line up with PoseNet's).
        """
        if relative_to not in RELATIVE_TO:
            raise UsageError(f"relative_to must be one of {', '.join(RELATIVE_TO)}, not {relative_to!r}")
        if relative_to == "chair":
            row = self._rows(self.centres[None])[0]
            if root_position is None and root_rotation is None and root_yaw is None:
                return row
            p, _, single = root_frames(root_position, root_rotation, root_yaw=root_yaw)
            return row if single else np.repeat(row[None], len(p), axis=0)
        if root_position is None:
            raise UsageError("the interaction sensor relative to the root needs root_position (3,) or (T, 3)")
        p, r, single = root_frames(root_position, root_rotation, root_yaw=root_yaw)
        # (R^T d)_i = sum_j R_ji d_j: the row vector d times R, batched over frames
        relative = np.matmul(self._centres_scene[None] - p[:, None, :], r)  # (T, N, 3)
        rows = self._rows(relative)
        return rows[0] if single else rows

    def _rows(self, centres: np.ndarray) -> np.ndarray:
        """(T, N, 3) centres -> (T, 4 N) float32 rows: per voxel x, y, z, occupancy."""
        out = np.empty(centres.shape[:2] + (INTERACTION_VALUES_PER_CELL,), dtype=np.float32)
        out[..., :3] = centres
        out[..., 3] = self.occupancy
        return out.reshape(len(centres), -1)


def split_interaction(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4 N) interaction values -> (centres (..., N, 3), occupancy (..., N)), views into ``values``."""
    v = np.asarray(values)
    if v.ndim == 0 or v.shape[-1] % INTERACTION_VALUES_PER_CELL:
        raise UsageError(f"interaction values come in fours (x, y, z, occupancy) per voxel, not {v.shape}")
    cells = v.reshape(v.shape[:-1] + (-1, INTERACTION_VALUES_PER_CELL))
    return cells[..., :3], cells[..., 3]


# ---- E: the environment cylinder --------------------------------------------------------------------------
class EnvironmentSensor:
    """E for one chair: the occupancy of the cylinder's sample spheres around each root.

    Every frame asks the chair's distance at its points; all frames go to open3d in one batch, and only
    the points that can be within a sphere radius of the chair are asked at all (within the sphere
    around the chair's bounding box, tested in the root frame where the points are fixed): the others
    store 0 without a query, and a frame whose cylinder cannot reach the chair costs next to nothing.

    Attributes: ``points`` (P, 3) the sample points in the root frame (layout order), ``layer``,
    ``ring``, ``angle_rad`` (P,) each point's layer, ring and angle from the facing direction,
    ``reach_m`` the sphere radius, ``solid`` whether inside the chair counts as d = 0.
    """

    def __init__(self, chair: ChairMesh, settings: EnvironmentSettings | None = None) -> None:
        self.chair = _chair(chair)
        self.settings = EnvironmentSettings() if settings is None else settings
        if not isinstance(self.settings, EnvironmentSettings):
            raise UsageError(f"settings must be EnvironmentSettings, not {type(self.settings).__name__}")
        s = self.settings
        ring, angle = [], []
        for k, count in enumerate(s.ring_counts):
            ring += [k] * count
            angle += list(2.0 * np.pi * np.arange(count) / count)
        ring, angle = np.tile(np.array(ring, dtype=np.int64), s.layers), np.tile(np.array(angle), s.layers)
        self.layer = np.repeat(np.arange(s.layers), s.points_per_layer)
        self.ring, self.angle_rad = ring, angle
        radius = ring * s.ring_spacing_m
        self.points = np.stack([radius * np.cos(angle), radius * np.sin(angle), self.layer * s.layer_spacing_m], axis=1)
        self.reach_m = float(s.reach_m)
        self.solid = mesh_is_closed(chair) if s.solid is None else s.solid
        low, high = self._low, self._high = chair.bounds
        self._centre_scene = chair.to_scene((low + high) / 2.0)
        self._bound = float(np.linalg.norm(high - low) / 2.0) + self.reach_m  # chair sphere + a sample sphere
        self._points_sq = np.einsum("pi,pi->p", self.points, self.points)
        self._cylinder_centre = np.array([0.0, 0.0, s.height_m / 2.0 if s.layers > 1 else 0.0])
        self._cylinder_bound = float(np.hypot(s.radius_m, self._cylinder_centre[2]))

    @property
    def size(self) -> int:
        return self.settings.size

    def points_scene(self, root_position, root_rotation=None, *, root_yaw=None) -> np.ndarray:
        """The sample points in the scene: (P, 3) for one root, (T, P, 3) for T."""
        p, r, single = root_frames(root_position, root_rotation, root_yaw=root_yaw)
        scene = np.einsum("tij,pj->tpi", r, self.points) + p[:, None, :]  # R x_root + p per frame
        return scene[0] if single else scene

    def sense(self, root_position, root_rotation=None, *, root_yaw=None) -> np.ndarray:
        """The environment values: (size,) for one root, (T, size) for T (layout in the module docstring)."""
        p, r, single = root_frames(root_position, root_rotation, root_yaw=root_yaw)
        values = np.zeros((len(p), self.size), dtype=np.float32)
        # Culling, in the root frame where the sample points are fixed: the chair lies inside the sphere
        # around its bounding box's centre c, so a point farther than that sphere's radius plus a sample
        # radius from c stores 0. First whole frames (the cylinder's own bounding sphere), then points.
        c = np.matmul((self._centre_scene - p)[:, None, :], r)[:, 0]  # (T, 3) R^T (c - p)
        frames = np.flatnonzero(np.linalg.norm(c - self._cylinder_centre, axis=1) <= self._cylinder_bound + self._bound)
        pairs = [self._candidates(frames[k:k + FRAME_CHUNK], c[frames[k:k + FRAME_CHUNK]])
                 for k in range(0, len(frames), FRAME_CHUNK)]
        if pairs:
            frame, i = (np.concatenate(side) for side in zip(*pairs))
            # root frame -> scene -> chair frame: x_chair = Rc^T (R x_root + p - tc)
            local = self.chair.to_chair(np.einsum("nij,nj->ni", r[frame], self.points[i]) + p[frame])
            # exact now: the distance to the bounding box is a lower bound of the distance to the chair
            gap = np.maximum(np.maximum(self._low - local, local - self._high), 0.0)
            near = np.einsum("ij,ij->i", gap, gap) < self.reach_m ** 2
            # every frame's remaining points in one open3d query
            values[frame[near], i[near]] = _occupancy(chair_distance(self.chair, local[near], self.solid), self.reach_m)
        return values[0] if single else values

    def _candidates(self, frames: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(frame, point) index pairs within the chair's sphere plus a sample radius; c (F, 3) the
        chair's centre in each frame's root frame. |x - c|^2 = |x|^2 - 2 x.c + |c|^2 for all pairs."""
        d2 = self._points_sq[None, :] - 2.0 * (c @ self.points.T) + np.einsum("ti,ti->t", c, c)[:, None]
        t, i = np.nonzero(d2 <= self._bound ** 2)
        return frames[t], i


# ---- one call each ----------------------------------------------------------------------------------------
def interaction_sensor(chair: ChairMesh, root_position=None, root_rotation=None, *, root_yaw=None,
                       relative_to: str = "root", settings: InteractionSettings | None = None) -> np.ndarray:
    """I for a chair and a root (or T roots): InteractionSensor(chair, settings).sense(...). Build the
    sensor once and call ``sense`` per take when sensing a chair more than once."""
    return InteractionSensor(chair, settings).sense(root_position, root_rotation, root_yaw=root_yaw,
                                                    relative_to=relative_to)


def environment_sensor(chair: ChairMesh, root_position, root_rotation=None, *, root_yaw=None,
                       settings: EnvironmentSettings | None = None) -> np.ndarray:
    """E for a chair and a root (or T roots): EnvironmentSensor(chair, settings).sense(...)."""
    return EnvironmentSensor(chair, settings).sense(root_position, root_rotation, root_yaw=root_yaw)
