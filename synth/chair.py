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
from fusion.align import RigidTransform

MAX_CHAIR_EXTENT_M = 5.0  # as ingest.chairs: a chair larger than this is a mesh in mm or cm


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
        if not np.all(np.isfinite(v)):
            raise InputError(f"{where}: vertex {int(np.argmin(np.isfinite(v).all(axis=1)))} is not finite")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or f.dtype.kind not in "iu":
            raise InputError(f"{where}: triangles must be (F >= 1, 3) vertex indices, not {f.dtype} {f.shape}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InputError(f"{where}: a triangle names vertex {int(f.max())}, the mesh has {v.shape[0]}")
        extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
        if extent > MAX_CHAIR_EXTENT_M:
            raise InputError(f"{where}: the chair is {extent:.1f} units across: chair meshes are in metres "
                             "(is this one in millimetres or centimetres?)")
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

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) -> (...) m, negative inside the mesh (meaningful for a closed mesh: open3d decides
        inside by counting ray crossings)."""
        shape, q = self._query(points)
        return self._raycasting().compute_signed_distance(q).numpy().astype(np.float64).reshape(shape)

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
