"""Shared test fixtures: the real recordings in ../shared/data/real, when present; one torch thread."""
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


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``): the
    networks' small matrices gain nothing from two, and on the test machine's two shared cores torch's
    thread pool spin-waits on a busy core and turns a millisecond step into half a second."""
    import torch  # here, not at the top: most test modules never load torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def mvnx_joint_point(take, segment: str, point: str):
    """(T, 3) an MVNX joint point in the world: segment position + segment orientation applied to the
    point's offset (the independent expectation that skeleton and retarget tests hold SMPL joints to)."""
    import numpy as np

    from core.conventions import MVN_SEGMENTS
    from core.rotations import quat_to_matrix

    i = MVN_SEGMENTS.index(segment)
    offset = {s.label: s for s in take.file.subject.segments}[segment].point(point).position
    return take.position[:, i] + np.einsum("tij,j->ti", quat_to_matrix(take.orientation[:, i]), offset)
