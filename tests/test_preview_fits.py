"""Kinect fits arriving live: JSON lines over loopback UDP, and a BEHAVE folder written frame by frame."""
from __future__ import annotations

import json
import os
import pickle
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from core.errors import DeviceError, UsageError
from preview.fits_source import FitFolderWatcher, FitLineDecoder, UdpFitSource

WAIT_S = 5.0  # longest a test waits for loopback datagrams; they arrive within milliseconds


def plain(values) -> list:
    return [v if isinstance(v, str) else float(v) for v in values]


def line(t: float, *, pose=None, trans=(0.1, 0.2, 0.9), betas=None, **extra) -> dict:
    out = {"t": t, "pose": plain(np.full(72, 0.01 * t) if pose is None else pose), "trans": plain(trans), **extra}
    if betas is not None:
        out["betas"] = plain(betas)
    return out


def encode(*lines) -> bytes:
    """Lines of a datagram: dicts as JSON, str as written, bytes as they are."""
    raw = [json.dumps(x).encode() if isinstance(x, dict) else x.encode() if isinstance(x, str) else x for x in lines]
    return b"".join(r + b"\n" for r in raw)


# ---- the line decoder ----------------------------------------------------------------------------
def test_a_datagram_of_several_lines_gives_one_frame_per_line_in_order():
    decoder = FitLineDecoder("udp://test")
    frames = decoder.feed(encode(line(1.0, betas=np.arange(10)), line(1.033)) + b"\r\n\n")
    assert [f.time_s for f in frames] == [1.0, 1.033]
    assert frames[0].poses.shape == (72,) and frames[0].poses[0] == pytest.approx(0.01)
    assert frames[0].trans.tolist() == [0.1, 0.2, 0.9] and frames[0].source == "udp://test"
    assert frames[1].betas.tolist() == list(range(10))  # a line without betas keeps the last ones
    assert not decoder.rejected and decoder.frames == 2


def test_frames_before_any_betas_have_an_empty_shape():
    frame = FitLineDecoder().feed(encode(line(0.5)))[0]
    assert frame.betas.shape == (0,)


def test_bad_lines_are_counted_by_reason_and_the_good_ones_around_them_kept():
    decoder = FitLineDecoder()
    bad = [
        b"{not json",                                   # not_json
        b"\xff\xfe garbage",                            # not_utf8
        "[1, 2, 3]",                                    # not_object
        {"pose": [0.0] * 72, "trans": [0, 0, 0]},      # missing_key (t)
        line(1.0, pose=[0.0] * 71),                     # wrong_length
        line(1.0, trans=(0.0, 0.0)),                    # wrong_length
        line(1.0, betas=[]),                            # wrong_length
        line(1.0, pose=["0.1"] * 72),                   # not_numeric: strings are not numbers
        {**line(1.0), "t": True},                       # not_numeric: a bool is not a time
        {**line(1.0), "t": float("nan")},              # not_finite: json writes NaN
        line(1.0, trans=(0.0, float("inf"), 0.0)),      # not_finite: json writes Infinity
    ]
    frames = decoder.feed(encode(line(0.0), *bad, line(2.0)))
    assert [f.time_s for f in frames] == [0.0, 2.0]
    assert decoder.rejected == {"not_json": 1, "not_utf8": 1, "not_object": 1, "missing_key": 1,
                                "wrong_length": 3, "not_numeric": 2, "not_finite": 2}
    assert "not_finite" in decoder.last_rejection and "trans" in decoder.last_rejection


def test_a_datagram_of_random_bytes_never_raises():
    rng = np.random.default_rng(7)
    decoder = FitLineDecoder()
    for _ in range(200):
        decoder.feed(rng.integers(0, 256, int(rng.integers(1, 400)), dtype=np.uint8).tobytes())
    assert sum(decoder.rejected.values()) > 0 and decoder.frames == 0


def test_deeply_nested_json_is_a_rejected_line_not_a_crash():
    decoder = FitLineDecoder()
    assert decoder.feed(b"[" * 100_000 + b"]" * 100_000) == []
    assert sum(decoder.rejected.values()) == 1


# ---- UDP on loopback -----------------------------------------------------------------------------
def poll_until(source, count: int) -> list:
    frames, deadline = [], time.monotonic() + WAIT_S
    while len(frames) < count and time.monotonic() < deadline:
        frames += source.poll()
        time.sleep(0.005)
    return frames


def test_datagrams_sent_to_the_source_port_arrive_as_frames():
    with UdpFitSource(port=0) as source, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        assert source.port > 0 and source.host == "127.0.0.1"
        sender.sendto(encode(line(0.0, betas=[0.5] * 10)), ("127.0.0.1", source.port))
        sender.sendto(encode(line(0.033), b"{broken", line(0.066)), ("127.0.0.1", source.port))
        frames = poll_until(source, 3)
        assert [f.time_s for f in frames] == [0.0, 0.033, 0.066]
        assert frames[2].betas.tolist() == [0.5] * 10
        assert frames[0].source == f"udp://127.0.0.1:{source.port}"
        deadline = time.monotonic() + WAIT_S
        while not source.rejected and time.monotonic() < deadline:
            time.sleep(0.005)
        assert source.rejected == {"not_json": 1} and source.dropped == 0 and source.failure is None
        assert source.poll() == []


def test_a_slow_poll_drops_the_oldest_frames_and_counts_them():
    with UdpFitSource(queue_size=4) as source, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        sender.sendto(encode(*(line(0.1 * i) for i in range(10))), ("127.0.0.1", source.port))
        deadline = time.monotonic() + WAIT_S
        while source.dropped < 6 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert source.dropped == 6
        assert [f.time_s for f in source.poll()] == pytest.approx([0.6, 0.7, 0.8, 0.9])


def test_close_releases_the_port_and_a_busy_port_is_a_device_error():
    source = UdpFitSource()
    port = source.port
    with pytest.raises(DeviceError):
        UdpFitSource(port=port)
    source.close()
    source.close()  # twice is fine
    UdpFitSource(port=port).close()
    with pytest.raises(UsageError):
        UdpFitSource(queue_size=0)


# ---- a folder written by the fitter --------------------------------------------------------------
def fit_bytes(t: float, dim: int = 72) -> bytes:
    pose = np.zeros(dim, np.float32)
    pose[0] = t
    return pickle.dumps({"pose": pose, "betas": np.full(10, 0.5, np.float32),
                         "trans": np.array([t, 0.0, 0.9], np.float32), "score": 0.9}, protocol=2)


def write(seq: Path, name: str, data: bytes, fit: str = "fit01", age_s: float = 0.0) -> Path:
    folder = seq / name / "person" / fit
    folder.mkdir(parents=True, exist_ok=True)
    file = folder / "person_fit.pkl"
    file.write_bytes(data)
    if age_s:
        stamp = time.time() - age_s
        os.utime(file, (stamp, stamp))
    return file


def test_frames_are_returned_once_as_their_files_appear(tmp_path):
    seq = tmp_path / "Date01_Sub01_chair"
    watcher = FitFolderWatcher(seq)
    assert watcher.poll() == []  # the fitter has not made the folder yet
    write(seq, "t0000.000", fit_bytes(0.0))
    write(seq, "t0000.033", fit_bytes(0.033))
    first = watcher.poll()
    assert [f.time_s for f in first] == pytest.approx([0.0, 0.033])
    assert first[1].poses[0] == pytest.approx(0.033) and first[1].trans.tolist() == pytest.approx([0.033, 0, 0.9])
    assert first[0].betas.shape == (10,) and first[0].source.endswith("person_fit.pkl")
    (seq / "t0000.066" / "person").mkdir(parents=True)  # the folder is made before the fit is written
    assert watcher.poll() == []
    write(seq, "t0000.066", fit_bytes(0.066))
    assert [f.time_s for f in watcher.poll()] == pytest.approx([0.066])
    assert watcher.poll() == [] and not watcher.rejected


def test_a_half_written_file_is_not_corrupt_and_is_read_once_complete(tmp_path):
    seq = tmp_path / "seq"
    watcher = FitFolderWatcher(seq, min_age_s=0.0)
    data = fit_bytes(1.0)
    file = write(seq, "t0001.000", data[: len(data) // 2])
    assert watcher.poll() == []  # it does not load, but it was not seen before: may still grow
    with file.open("ab") as handle:
        handle.write(data[len(data) // 2:])
    frames = watcher.poll()
    assert [f.time_s for f in frames] == [1.0] and not watcher.rejected


def test_a_recently_written_file_that_does_not_load_waits_for_min_age(tmp_path):
    seq = tmp_path / "seq"
    watcher = FitFolderWatcher(seq, min_age_s=60.0)
    write(seq, "t0001.000", b"\x80\x02truncated")
    for _ in range(3):  # unchanged across polls, but written just now: the fitter may be mid-write
        assert watcher.poll() == []
    assert not watcher.rejected


def test_a_complete_corrupt_pickle_is_counted_and_skipped_and_later_frames_still_come(tmp_path):
    seq = tmp_path / "seq"
    watcher = FitFolderWatcher(seq)
    write(seq, "t0000.000", b"\x80\x02this is no pickle", age_s=5.0)
    write(seq, "t0000.033", fit_bytes(0.033), age_s=5.0)
    assert [f.time_s for f in watcher.poll()] == pytest.approx([0.033])
    assert not watcher.rejected  # first sight: the file might still be growing
    assert watcher.poll() == []
    assert watcher.rejected == {"corrupt": 1} and "t0000.000" in watcher.last_rejection
    write(seq, "t0000.066", fit_bytes(0.066))
    assert [f.time_s for f in watcher.poll()] == pytest.approx([0.066])
    assert watcher.rejected == {"corrupt": 1}  # counted once, not at every poll


def test_a_pickle_that_names_other_globals_is_refused_as_corrupt_without_running(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(tmp_path / "pwned"),))

    seq = tmp_path / "seq"
    write(seq, "t0000.000", pickle.dumps({"pose": Evil()}), age_s=5.0)
    watcher = FitFolderWatcher(seq)
    watcher.poll()
    watcher.poll()
    assert watcher.rejected == {"corrupt": 1} and not (tmp_path / "pwned").exists()


def test_the_named_run_is_read_else_the_highest_numbered_one_present(tmp_path):
    seq = tmp_path / "seq"
    write(seq, "t0000.000", fit_bytes(0.1), fit="fit01")
    write(seq, "t0000.000", fit_bytes(0.2), fit="fit02")
    assert FitFolderWatcher(seq).poll()[0].poses[0] == pytest.approx(0.2)
    assert FitFolderWatcher(seq, fit="fit01").poll()[0].poses[0] == pytest.approx(0.1)
    with pytest.raises(UsageError):
        FitFolderWatcher(seq, fit="best")


def test_smplh_fits_are_reduced_to_the_72_smpl_values(tmp_path):
    seq = tmp_path / "seq"
    write(seq, "t0000.000", fit_bytes(0.3, dim=156))
    frame = FitFolderWatcher(seq).poll()[0]
    assert frame.poses.shape == (72,) and frame.poses[0] == pytest.approx(0.3)
