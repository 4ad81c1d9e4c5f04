"""Fusion of inertial poses with Kinect SMPL fits: time and space alignment, chair pose, merge, smoothing, metrics. Arrays and Motions in and out; no files."""
