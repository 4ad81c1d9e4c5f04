"""Shared test fixtures: the real recordings in ../shared/data/real, when present."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI (CI=true) replays the same examples every run, so a submission's result does not depend on the
# draw; local runs keep exploring new random examples (and `make fuzz` runs atheris for longer).
settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

ROOT = Path(__file__).resolve().parent.parent
REAL_DATA = ROOT.parent / "shared" / "data" / "real"
STREAMS = ROOT / "data" / "streams"


@pytest.fixture
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not found at {REAL_DATA} (the ../shared folder beside the project is absent)")
    return REAL_DATA


def mvnx_joint_point(take, segment: str, point: str):
    """(T, 3) an MVNX joint point in the world: segment position + segment orientation applied to the
    point's offset (the independent expectation that skeleton and retarget tests hold SMPL joints to)."""
    import numpy as np

    from core.conventions import MVN_SEGMENTS
    from core.rotations import quat_to_matrix

    i = MVN_SEGMENTS.index(segment)
    offset = {s.label: s for s in take.file.subject.segments}[segment].point(point).position
    return take.position[:, i] + np.einsum("tij,j->ti", quat_to_matrix(take.orientation[:, i]), offset)
