"""Every registered decoder against hostile input: random bytes, bit flips, truncations, huge length
fields and NaN/inf floats spliced into valid traffic. No exception may escape, and nothing emitted
may carry a NaN, an infinity or a non-unit quaternion (to_json must serialise with allow_nan=False).
"""
from __future__ import annotations

import functools
import json
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.samples import Sample
from devices.registry import KINDS
from sim.segment_motion import generate_motion

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NAN_INF = [struct.pack(fmt, v) for fmt in (">f", "<f", ">d", "<d") for v in (math.nan, math.inf, -math.inf)]


@functools.lru_cache(maxsize=None)
def valid_units(kind_name: str) -> tuple[bytes, ...]:
    motion = generate_motion(0.5, 240.0)
    return tuple(data for _, data in KINDS[kind_name].codec().encode_motion(motion))


def feed_all(kind_name: str, units: list[bytes]) -> list:
    kind = KINDS[kind_name]
    decoder = kind.decoder()
    items = []
    if decoder.FRAMING == "stream":
        items += decoder.feed(b"".join(units))
    else:
        for unit in units:
            items += decoder.feed(unit)
    items += decoder.finish()
    decoder.outgoing()
    assert decoder.gaps >= 0
    return items


def assert_clean(kind_name: str, items: list) -> None:
    to_json = KINDS[kind_name].codec().to_json
    for item in items:
        json.dumps(to_json(item), allow_nan=False)  # raises on NaN/inf anywhere in the output
        if isinstance(item, Sample):
            for name, array in item.fields().items():
                assert np.all(np.isfinite(array)), f"{kind_name}: non-finite {name}"
            if item.quaternion is not None:
                norms = np.linalg.norm(item.quaternion, axis=-1)
                np.testing.assert_allclose(norms, 1.0, atol=1e-6, err_msg=f"{kind_name}: non-unit quaternion")


KIND_NAMES = sorted(KINDS)


@pytest.mark.parametrize("kind_name", KIND_NAMES)
def test_valid_stream_decodes_to_clean_samples(kind_name):
    items = feed_all(kind_name, list(valid_units(kind_name)))
    assert sum(isinstance(i, Sample) for i in items) > 0
    assert_clean(kind_name, items)


@pytest.mark.parametrize("kind_name", KIND_NAMES)
@FUZZ
@given(data=st.lists(st.binary(max_size=400), max_size=20))
def test_random_bytes_never_raise_or_emit_bad_values(kind_name, data):
    assert_clean(kind_name, feed_all(kind_name, data))


@pytest.mark.parametrize("kind_name", KIND_NAMES)
@FUZZ
@given(data=st.data())
def test_mutated_valid_traffic_never_raises_or_emits_bad_values(kind_name, data):
    units = list(valid_units(kind_name))[:40]
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(units) - 1))
        unit = bytearray(units[i])
        if not unit:
            continue
        how = data.draw(st.sampled_from(["flip", "truncate", "ff", "nan", "zero"]))
        pos = data.draw(st.integers(0, len(unit) - 1))
        if how == "flip":
            unit[pos] ^= 1 << data.draw(st.integers(0, 7))
        elif how == "truncate":
            del unit[pos:]
        elif how == "ff":  # a huge length or count field
            unit[pos:pos + 4] = b"\xff\xff\xff\xff"
        elif how == "zero":
            unit[pos:pos + 4] = b"\x00\x00\x00\x00"
        else:
            patch = data.draw(st.sampled_from(NAN_INF))
            unit[pos:pos + len(patch)] = patch
        units[i] = bytes(unit)
    assert_clean(kind_name, feed_all(kind_name, units))
