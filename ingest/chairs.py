"""Chair files: per-frame chair poses (.npz or .json) and chair meshes (anything open3d reads).

A pose maps mesh points into the scene: x_scene = R x_mesh + t, metres (body.fits.ChairPoses);
fusion.chair averages them into the session's pose and finds the joints the chair touches.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from body.fits import ChairPoses
from body.skeleton import axis_angle_to_matrix
from core.conventions import QUATERNION_NORM_TOLERANCE
from core.errors import InputError
from core.files import atomic_output, load_npz
from core.rotations import quat_to_matrix

ROTATION_KEYS = ("rotation", "quaternion", "rotvec")
ORTHONORMAL_TOLERANCE = 1e-3  # |R^T R - I| and |det R - 1| above this: not a rotation (float32 files are ~1e-6)
MESH_SAMPLES = 5000  # surface points sampled on a mesh: ~1 cm spacing on a chair's ~2.5 m^2 surface
MESH_SEED = 0
MAX_CHAIR_EXTENT_M = 5.0  # a chair larger than this is a mesh in mm or cm, not metres


def check_chair_vertices(vertices: np.ndarray, where: str) -> None:
    """InputError naming ``where`` for a non-finite vertex or a chair larger than MAX_CHAIR_EXTENT_M
    (a mesh in millimetres or centimetres). The surface points sampled on the triangles lie within
    the vertices' box, so the vertices' extent is the chair's."""
    if not np.all(np.isfinite(vertices)):
        raise InputError(f"{where}: vertex {int(np.argmin(np.isfinite(vertices).all(axis=1)))} is not finite")
    extent = float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))
    if extent > MAX_CHAIR_EXTENT_M:
        raise InputError(f"{where}: the chair is {extent:.1f} units across: chair meshes are in metres "
                         "(is this one in millimetres or centimetres?)")


# ---- per-frame poses ------------------------------------------------------------------------------
def _frame_rotation(where: str, frame: int, encoding: str, value) -> np.ndarray:
    """One frame's rotation from its encoding -> (3, 3); InputError naming the frame when bad."""
    shape = {"rotation": (3, 3), "quaternion": (4,), "rotvec": (3,)}[encoding]
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: frame {frame}: {encoding} is not numeric") from None
    if v.shape != shape:
        raise InputError(f"{where}: frame {frame}: {encoding} must have shape {shape}, not {v.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{where}: frame {frame}: {encoding} is not finite")
    if encoding == "quaternion":
        norm = float(np.linalg.norm(v))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise InputError(f"{where}: frame {frame}: quaternion (w, x, y, z) has norm {norm:.4f}, not 1")
        return quat_to_matrix(v / norm)
    if encoding == "rotvec":
        return axis_angle_to_matrix(v)
    error = max(float(np.abs(v.T @ v - np.eye(3)).max()), abs(float(np.linalg.det(v)) - 1.0))
    if error > ORTHONORMAL_TOLERANCE:
        raise InputError(f"{where}: frame {frame}: the rotation matrix is not a rotation (orthonormality "
                         f"or determinant off by {error:.3g})")
    u, _, vt = np.linalg.svd(v)  # the nearest rotation: removes the file's rounding
    return u @ vt


def _assemble(where: str, times, translations, encodings, rotations, valid) -> ChairPoses:
    f = len(times)
    if f == 0:
        raise InputError(f"{where}: no chair pose frame")
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (f,) or not np.all(np.isfinite(t)):
        bad = int(np.argmin(np.isfinite(t))) if t.shape == (f,) else 0
        raise InputError(f"{where}: frame {bad}: time must be a finite number of seconds")
    steps = np.diff(t)
    if np.any(steps <= 0):
        raise InputError(f"{where}: frame {int(np.argmax(steps <= 0)) + 1}: times must increase")
    ok = np.ones(f, bool) if valid is None else np.asarray(valid, dtype=bool)
    rot = np.tile(np.eye(3), (f, 1, 1))
    trans = np.zeros((f, 3))
    for i in range(f):
        if not ok[i]:
            continue  # an invalid frame may hold anything (NaN from a failed fit)
        tr = np.asarray(translations[i], dtype=np.float64)
        if tr.shape != (3,) or not np.all(np.isfinite(tr)):
            raise InputError(f"{where}: frame {i}: translation must be 3 finite metres, not {tr.tolist()}")
        trans[i] = tr
        rot[i] = _frame_rotation(where, i, encodings[i], rotations[i])
    return ChairPoses(t, rot, trans, ok)


def _encoding_of(where: str, keys) -> str:
    present = [k for k in ROTATION_KEYS if k in keys]
    if len(present) != 1:
        raise InputError(f"{where}: needs exactly one of {', '.join(ROTATION_KEYS)}, found "
                         f"{', '.join(present) or 'none'}")
    return present[0]


def load_chair_poses(path) -> ChairPoses:
    """Per-frame chair poses (mesh -> scene) from an .npz or a .json file.

    .npz keys: ``time`` (F,) s on the Kinect clock; ``translation`` (F, 3) m; the rotation as exactly
    one of ``rotation`` (F, 3, 3) matrices, ``quaternion`` (F, 4) (w, x, y, z) or ``rotvec`` (F, 3)
    axis-angle rad; optional ``valid`` (F,) bool (default all true).
    .json: a list (or {"frames": [...]}) of objects {"time": s, "translation": [x, y, z],
    one of "rotation": [[3], [3], [3]] (row-major) | "quaternion": [w, x, y, z] | "rotvec": [x, y, z],
    optional "valid": bool}.
    A pose maps mesh points into the scene: x_scene = R x_mesh + t. Frames marked invalid may hold
    NaN (they are ignored). InputError naming the file and the frame for a wrong shape, a non-finite
    value in a valid frame, a quaternion of non-unit norm, a matrix that is not a rotation, or
    times that do not increase.
    """
    path = Path(path)
    where = str(path)
    if path.suffix.lower() == ".npz":
        arrays = load_npz(path, "chair pose npz")
        for key in ("time", "translation"):
            if key not in arrays:
                raise InputError(f"{where}: key {key!r} is missing")
        encoding = _encoding_of(where, arrays)
        t = np.asarray(arrays["time"])
        f = t.shape[0] if t.ndim == 1 else -1
        for key in ("translation", encoding) + (("valid",) if "valid" in arrays else ()):
            if t.ndim != 1 or arrays[key].shape[:1] != (f,):
                raise InputError(f"{where}: key {key!r} has shape {arrays[key].shape}, the times {t.shape}: "
                                 "every key needs one row per frame")
        return _assemble(where, t, arrays["translation"], [encoding] * f, arrays[encoding], arrays.get("valid"))
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{where}: no such file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{where}: not readable JSON ({exc})") from None
        frames = data.get("frames") if isinstance(data, dict) else data
        if not isinstance(frames, list):
            raise InputError(f"{where}: expected a list of frames (or {{\"frames\": [...]}})")
        times, translations, encodings, rotations, valid = [], [], [], [], []
        for i, frame in enumerate(frames):
            if not isinstance(frame, dict) or "time" not in frame or "translation" not in frame:
                raise InputError(f"{where}: frame {i}: needs an object with time, translation and a rotation")
            encoding = _encoding_of(f"{where}: frame {i}", frame)
            try:
                times.append(float(frame["time"]))
            except (TypeError, ValueError):
                raise InputError(f"{where}: frame {i}: time is not a number") from None
            translations.append(frame["translation"])
            encodings.append(encoding)
            rotations.append(frame[encoding])
            valid.append(bool(frame.get("valid", True)))
        return _assemble(where, times, translations, encodings, rotations, valid)
    raise InputError(f"{where}: chair poses must be an .npz or a .json file")


# ---- the mesh ---------------------------------------------------------------------------------------
def _read_triangle_mesh(path: Path):
    """open3d's triangle mesh of ``path`` (empty where the file holds none), its warnings silenced;
    InputError for a missing file."""
    import open3d as o3d

    if not path.is_file():
        raise InputError(f"{path}: no such chair mesh file")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return o3d.io.read_triangle_mesh(str(path))


def load_chair_mesh(path, *, samples: int = MESH_SAMPLES, seed: int = MESH_SEED) -> np.ndarray:
    """Surface points (P, 3) m in mesh coordinates of a chair mesh (.ply, .obj, ... anything
    open3d reads) or point cloud: the vertices plus ``samples`` points sampled uniformly on the
    triangles (seeded: the same file gives the same points), so a sparse mesh with large faces
    still has points near every part of its surface. A point cloud gives its points.
    InputError for a missing, unreadable or empty file, non-finite vertices, or a chair larger
    than MAX_CHAIR_EXTENT_M (a mesh in millimetres or centimetres: convert it to metres).
    """
    import open3d as o3d

    path = Path(path)
    mesh = _read_triangle_mesh(path)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        if vertices.size == 0:
            vertices = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
        if vertices.size == 0:
            raise InputError(f"{path}: not a readable mesh or point cloud, or it has no vertices")
        check_chair_vertices(vertices, str(path))
        points = vertices
        if len(mesh.triangles) > 0 and samples > 0:
            o3d.utility.random.seed(int(seed))
            sampled = np.asarray(mesh.sample_points_uniformly(number_of_points=int(samples)).points)
            points = np.concatenate([vertices, sampled])
    return points


def save_chair_poses(poses: ChairPoses, path: str | Path) -> None:
    """Write per-frame chair poses as the .npz that ``load_chair_poses`` reads (rotation matrices;
    atomically: a temporary file, then a rename)."""
    with atomic_output(path, "wb") as handle:
        np.savez(handle, time=poses.time, rotation=poses.rotation, translation=poses.translation, valid=poses.valid)


def save_chair_points(points: np.ndarray, path: str | Path) -> None:
    """Write chair surface points (P, 3) m as a point-cloud .ply that ``load_chair_mesh`` reads."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise OSError(f"cannot write {path}")


def load_chair_triangles(path) -> tuple[np.ndarray, np.ndarray]:
    """A chair mesh file (.ply, .obj, ... anything open3d reads as a triangle mesh) as (vertices
    (V, 3) m, triangles (F, 3) vertex indices), as the file holds them (synth.chair.ChairMesh places
    and checks them). InputError for a missing or unreadable file, a file without triangles (a
    point cloud is no mesh: the sensors need a surface), non-finite vertices, or a chair larger than
    MAX_CHAIR_EXTENT_M (a mesh in millimetres or centimetres)."""
    path = Path(path)
    mesh = _read_triangle_mesh(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if vertices.size == 0 or triangles.size == 0:
        raise InputError(f"{path}: not a triangle mesh (no vertices or no triangles): the chair needs a surface")
    check_chair_vertices(vertices, str(path))
    return vertices, triangles


def save_chair_triangles(vertices: np.ndarray, triangles: np.ndarray, path) -> None:
    """Write a triangle mesh (metres) as .ply or .obj (by the extension) that load_chair_triangles reads."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)))
    if not o3d.io.write_triangle_mesh(str(path), mesh):
        raise OSError(f"cannot write {path}")
