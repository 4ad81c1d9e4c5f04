"""The project's conventions, stated once and imported everywhere.

Units inside the tool are SI: metres, seconds, radians, m/s^2, rad/s. Codecs and file readers
convert at the boundary and say so in their docstrings.

World frame: Z up, right-handed (as Xsens ENU and AMASS). X and Y are horizontal; a device or
file that uses another frame (Y-up MVN types 01/03/05, NED/NWU Xbus, Y-up BVH) is converted in
its codec with the matrices below.

Quaternions: (w, x, y, z), scalar first, unit norm. The sign is only normalised (w >= 0) where a
comparison needs it. scipy's Rotation is (x, y, z, w) unless ``scalar_first=True``; every call in
this project passes ``scalar_first=True``.

A quaternion q describes the orientation of a sensor (or segment) frame S in the world W: it
rotates vectors given in S into W, v_W = q * v_S * q^-1.

Time: samples carry the device counter and device time as the device gives them, plus a session
time in integer nanoseconds from the session start on the host's monotonic clock.
"""
from __future__ import annotations

import numpy as np

# ---- units -------------------------------------------------------------------------------------
STANDARD_GRAVITY = 9.80665  # m/s^2 per g (CGPM 1901), used where devices report in g
DEG = np.pi / 180.0  # radians per degree
CM = 0.01  # metres per centimetre
MM = 0.001  # metres per millimetre
NS_PER_S = 1_000_000_000

# ---- quaternion order --------------------------------------------------------------------------
QUATERNION_ORDER = ("w", "x", "y", "z")
# A decoded quaternion whose norm is further than this from 1 is a corrupt value, not rounding:
# float32 devices are within 1e-6, fixed-point 12.20 within 1e-5; int16 boards (WitMotion) 1e-3.
QUATERNION_NORM_TOLERANCE = 0.02

# ---- frames: matrices that map vectors of a device frame into the world (Z up) ------------------
# Each row i gives world axis i in device coordinates, so v_world = M @ v_device.
FRAME_TO_WORLD: dict[str, np.ndarray] = {
    # East-North-Up: the world frame itself (x east, y north, z up).
    "ENU": np.eye(3),
    # North-East-Down: x_w = y_ned (east), y_w = x_ned (north), z_w = -z_ned.
    "NED": np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),
    # North-West-Up: x_w = -y_nwu (east = -west), y_w = x_nwu (north), z_w = z_nwu.
    "NWU": np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    # Y-up right-handed (MVN types 01 and 03, BVH): x_w = z_yup, y_w = x_yup, z_w = y_yup.
    # MVN's Y-up frame is its Z-up frame with axes (x, y, z) -> (y, z, x), as the MVN BVH export shows.
    "YUP": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}

# ---- time --------------------------------------------------------------------------------------
def seconds_to_ns(seconds: float) -> int:
    return int(round(seconds * NS_PER_S))


def ns_to_seconds(ns: int) -> float:
    return ns / NS_PER_S


# ---- Xsens MVN body segments (network stream order; id = index + 1) ----------------------------
MVN_SEGMENTS = (
    "Pelvis", "L5", "L3", "T12", "T8", "Neck", "Head",
    "RightShoulder", "RightUpperArm", "RightForeArm", "RightHand",
    "LeftShoulder", "LeftUpperArm", "LeftForeArm", "LeftHand",
    "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToe",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToe",
)
# Parent of each segment (index into MVN_SEGMENTS; -1 for the root), the tree of MVN's joints.
MVN_PARENTS = (-1, 0, 1, 2, 3, 4, 5, 4, 7, 8, 9, 4, 11, 12, 13, 0, 15, 16, 17, 0, 19, 20, 21)
MVN_PROP_IDS = (24, 25, 26, 27)
MVN_FINGER_SEGMENTS_PER_HAND = 20

# ---- SMPL --------------------------------------------------------------------------------------
SMPL_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# ---- foot contacts -----------------------------------------------------------------------------
# (T, 4) in MVNX footContactDefinition order.
FOOT_CONTACTS = ("left_heel", "left_toe", "right_heel", "right_toe")
