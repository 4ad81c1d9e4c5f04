"""The body model on arrays: the SMPL tree and FK, skeletons, the Motion type, retargeting between rigs, calibration and contact maths."""
