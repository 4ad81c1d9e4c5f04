"""The shipped recorded streams: present for every kind, made by our own generator, clean and damaged."""
from __future__ import annotations

import numpy as np
import pytest

from core.samples import Sample
from devices.decoding import decode_capture
from devices.registry import KINDS
from sim.streams import SHIPPED, stream_path, write_shipped_streams
from tests.conftest import STREAMS


def samples_of(kind_name, path):
    decoding = decode_capture(KINDS[kind_name], path)
    items = [i for i in decoding if isinstance(i, Sample)]
    return items, decoding.summary()


def test_every_kind_has_a_shipped_stream():
    assert {spec.kind for spec in SHIPPED} == set(KINDS)
    for spec in SHIPPED:
        for corrupt in (False, True):
            assert stream_path(STREAMS, KINDS[spec.kind], corrupt).is_file()


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("streams")
    write_shipped_streams(out)
    return out


@pytest.mark.parametrize("kind_name", sorted(KINDS))
def test_shipped_stream_is_what_the_generator_makes(kind_name, regenerated):
    shipped, _ = samples_of(kind_name, stream_path(STREAMS, KINDS[kind_name]))
    fresh, _ = samples_of(kind_name, stream_path(regenerated, KINDS[kind_name]))
    assert len(shipped) == len(fresh) > 0
    for a, b in zip(shipped[:: max(1, len(shipped) // 50)], fresh[:: max(1, len(fresh) // 50)]):
        assert a.counter == b.counter
        for name, array in a.fields().items():
            np.testing.assert_allclose(array, getattr(b, name), atol=1e-5)


@pytest.mark.parametrize("kind_name", sorted(KINDS))
def test_damaged_stream_loses_only_damaged_samples(kind_name):
    clean, clean_summary = samples_of(kind_name, stream_path(STREAMS, KINDS[kind_name]))
    damaged, summary = samples_of(kind_name, stream_path(STREAMS, KINDS[kind_name], corrupt=True))
    assert clean_summary["errors"] == {}
    assert sum(summary["errors"].values()) + summary["gaps"] > 0
    # at most ~10% of units are damaged or lost by the generator
    assert 0.8 * len(clean) <= len(damaged) <= len(clean)
