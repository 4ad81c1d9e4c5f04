"""The session quality report (`inspect SESSION --report OUT.html`): the page and its plots as a
mail client would get them, its numbers against summarize() and against what the test sessions were
made with (an injected gap, a known drift, a NaN sample, an idle device, a killed recorder), the
pure measures on hand-computed sequences, and the command line."""
from __future__ import annotations

import base64
import dataclasses
import json
import re
import struct
import zlib
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

import cli
from core.conventions import FOOT_CONTACTS, SMPL_JOINTS
from core.samples import LinkEvent, Sample
from core.version import tool_version
from devices.decoding import decode_capture
from devices.registry import KINDS
from ingest.clock import ClockEstimator
from ingest.session import SessionWriter, device_message_json, link_event_json, open_session, summarize
from jobs.session_report import (
    JITTER_GROUPS,
    clock_series,
    device_findings,
    device_timing,
    foot_skating_by_foot,
    jitter_by_group,
    stream_timing,
    write_session_report,
)
from sim.streams import stream_path
from tests.conftest import STREAMS

MS = 1_000_000
IMU_PERIOD_NS = 10 * MS  # 100 Hz
SKIPPED = range(100, 114)  # the injected gap: 14 samples never sent
NAN_AT = 200  # the one sample with a NaN quaternion
DRIFT_PPM = 40.0  # the imu's clock runs this much slow against the session clock
HOSTILE_SUBJECT = "<script>alert('P01')</script>"


# ---- sessions ---------------------------------------------------------------------------------------
def imu_sample(i: int, device_ns: int, session_ns: int) -> Sample:
    w = np.nan if i == NAN_AT else np.cos(i * 0.01)
    return Sample(device_kind="xbus", device_id="imu", counter=i, device_time_ns=device_ns, sensors=("imu",),
                  message="MTData2", quaternion=[[w, 0.0, 0.0, np.sin(i * 0.01)]], session_time_ns=session_ns)


def write_imu(writer: SessionWriter, *, count: int = 300, skipped=SKIPPED) -> None:
    """A 100 Hz MTi whose samples are placed by a real ClockEstimator as the recorder does, with the
    recorder's gap event and clock updates every second."""
    estimator = ClockEstimator()
    writer.add_device("imu", "xbus", url="serial:///dev/ttyUSB0")
    for i in range(count):
        device = 5_000 * MS + i * IMU_PERIOD_NS
        arrival = 1_000 * MS + round(i * IMU_PERIOD_NS * (1 + DRIFT_PPM * 1e-6)) + 200_000
        if i in skipped:
            continue
        writer.write_sample("imu", imu_sample(i, device, estimator.place(device, arrival)), arrival)
        if i == skipped.stop and len(skipped):
            writer.write_event("imu", arrival, {"type": "gap", "count": 1, "total": 1})
        if i % 100 == 99:
            writer.write_clock("imu", arrival, estimator.estimate().to_json())
    end = 1_000 * MS + count * IMU_PERIOD_NS + 500 * MS  # the stream ended: the link falls silent after it
    writer.write_event("imu", end, link_event_json(LinkEvent("xbus", "imu", "silent", end)))


def write_tracker(writer: SessionWriter) -> None:
    """A SlimeVR tracker without a clock: two sensors per datagram, one datagram every 10 ms."""
    writer.add_device("tracker", "slimevr", url="udp://0.0.0.0:6969")
    for k in range(200):
        arrival = 1_000 * MS + k * 10 * MS
        for sensor in ("sensor0", "sensor1"):
            sample = Sample(device_kind="slimevr", device_id="10.0.0.7:6969", counter=k, device_time_ns=None,
                            sensors=(sensor,), message="rotation_data", quaternion=[[1.0, 0.0, 0.0, 0.0]],
                            session_time_ns=arrival)
            writer.write_sample("tracker", sample, arrival)


def write_suit(writer: SessionWriter) -> None:
    """The shipped MVN stream, placed 5 ms after its device times (as tests/test_mvnx_writer does)."""
    writer.add_device("suit", "xsens-mvn", url="udp://0.0.0.0:9763")
    for item in decode_capture(KINDS["xsens-mvn"], stream_path(STREAMS, KINDS["xsens-mvn"])):
        t = (item.device_time_ns or 0) + 5 * MS
        if isinstance(item, Sample):
            writer.write_sample("suit", dataclasses.replace(item, session_time_ns=t), t + 1000)
        else:
            writer.write_event("suit", t, device_message_json(item))


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """A session with a gapped, drifting MTi holding a NaN, a clockless tracker, an MVN suit and an
    idle device; its report written once."""
    folder = tmp_path_factory.mktemp("full")
    path = folder / "full.mcap"
    writer = SessionWriter(path)
    writer.add_metadata("session", {"subject": HOSTILE_SUBJECT, "tool": "couch-mocap test"})
    write_imu(writer)
    write_tracker(writer)
    write_suit(writer)
    writer.add_device("idle", "witmotion", url="serial:///dev/ttyUSB1")
    writer.finish(final_metadata={"stats": {"imu": json.dumps({"gaps": 1, "decode_errors": {"bad_checksum": 2}})}})
    out = folder / "full.html"
    report = write_session_report(path, out)
    return path, out, report


@pytest.fixture(scope="module")
def imu_only(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("imu") / "imu.mcap"
    with SessionWriter(path) as writer:
        write_imu(writer, skipped=range(0))
    return path


# ---- the page as an e-mail client gets it ---------------------------------------------------------
class PageParser(HTMLParser):
    """Tags seen, <img> sources, table rows (cell texts) and the text of the whole page."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []
        self.images: list[str] = []
        self.rows: list[list[str]] = []
        self.text: list[str] = []
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs.get("src", ""))
        elif tag == "tr":
            self.rows.append([])
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.rows[-1].append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)


def parse_page(path: Path) -> PageParser:
    parser = PageParser()
    parser.feed(path.read_text(encoding="utf-8"))
    parser.close()
    return parser


def png_chunks(data: bytes) -> list[bytes]:
    """The chunk types of a PNG after checking its signature, every chunk's CRC and the image data's
    zlib stream (the PNG specification's structure, checked without an image library)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, kinds, idat = 8, [], b""
    while pos < len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        assert zlib.crc32(kind + body) == crc, f"chunk {kind!r} fails its CRC"
        kinds.append(kind)
        idat += body if kind == b"IDAT" else b""
        pos += 12 + length
    width, height = struct.unpack_from(">II", data, 16)
    assert kinds[0] == b"IHDR" and kinds[-1] == b"IEND" and width > 100 and height > 100
    assert zlib.decompress(idat)
    return kinds


def test_the_page_parses_and_holds_one_valid_png_data_uri_per_plot_and_nothing_external(full):
    _, out, report = full
    page = parse_page(out)
    assert len(page.images) == len(report["plots"]) == 4  # imu, tracker, suit; the body; none for idle
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        png_chunks(base64.b64decode(src.split(",", 1)[1], validate=True))
    assert not {"script", "link", "iframe", "object"} & set(page.tags)
    assert "http://" not in out.read_text() and "https://" not in out.read_text()


def test_the_header_names_the_file_tools_subject_duration_and_recovery(full):
    path, _, report = full
    summary = summarize(open_session(path))
    head = report["session"]
    assert head["path"] == str(path) and head["recorded_by"] == "couch-mocap test"
    assert head["report_tool_version"] == tool_version() and head["started_utc"]
    assert head["duration_s"] == pytest.approx(summary["duration_s"], abs=1e-3)
    assert head["recovered"] is False and head["problems"] == []


def test_text_from_the_session_is_escaped_not_markup(full):
    _, out, report = full
    page = parse_page(out)
    assert "script" not in page.tags
    assert HOSTILE_SUBJECT in "".join(page.text)  # shown to the reader as text
    assert "&lt;script&gt;" in out.read_text()
    assert report["session"]["subject"] == HOSTILE_SUBJECT


def test_per_device_numbers_in_the_report_and_its_table_are_summarizes(full):
    path, out, report = full
    summary = summarize(open_session(path))
    rows = {row[0]: row for row in parse_page(out).rows if row}
    header = rows["device"]
    for device_id, info in summary["devices"].items():
        entry = report["devices"][device_id]
        for key in ("kind", "samples", "rate_hz", "gaps", "duplicates", "stale", "drops", "link_events"):
            assert entry[key] == info[key], (device_id, key)
        assert rows[device_id][header.index("samples")] == str(info["samples"])
        assert rows[device_id][header.index("counter gaps")] == str(info["gaps"])
    assert report["devices"]["imu"]["decode_errors"] == {"bad_checksum": 2}
    json.dumps(report, allow_nan=False)


def test_the_injected_gap_is_found_with_the_samples_it_lost(full):
    _, _, report = full
    imu = report["devices"]["imu"]
    assert (imu["interval_gaps"], imu["samples_lost"]) == (1, len(SKIPPED))
    assert imu["longest_interval_ms"] == pytest.approx((len(SKIPPED) + 1) * IMU_PERIOD_NS / MS)
    assert imu["nominal_rate_hz"] == pytest.approx(100.0)
    gap = [f for f in report["findings"] if f["subject"] == "imu" and "gap" in f["text"]]
    assert len(gap) == 1 and gap[0]["severity"] == "warning"
    assert gap[0]["text"].startswith(f"imu: 1 gap, {len(SKIPPED)} samples lost")


def test_the_clock_drift_it_was_made_with_is_a_finding(full):
    _, _, report = full
    drift = [f for f in report["findings"] if f["subject"] == "imu" and "drift" in f["text"]]
    assert len(drift) == 1 and drift[0]["severity"] == "info"
    assert abs(int(re.search(r"drift (-?\d+) ppm", drift[0]["text"]).group(1)) - DRIFT_PPM) <= 2


def test_bad_input_gives_findings_not_crashes_idle_device_nan_sample_decode_errors(full):
    _, _, report = full
    texts = {(f["severity"], f["text"]) for f in report["findings"]}
    assert ("error", "idle: no samples recorded") in texts
    assert not [f for f in report["findings"] if "samples/s" in f["text"]]  # the lost samples explain the rate
    assert ("warning", "imu: 1 sample holds NaN or infinite values") in texts
    assert ("warning", "imu: 2 decode errors (bad_checksum: 2)") in texts
    assert report["devices"]["idle"]["samples"] == 0 and report["devices"]["idle"]["nominal_rate_hz"] is None
    severities = [f["severity"] for f in report["findings"]]
    assert severities == sorted(severities, key=("error", "warning", "info").index)


def test_a_clockless_tracker_has_no_nominal_rate_and_no_claimed_loss(full):
    _, _, report = full
    tracker = report["devices"]["tracker"]
    assert tracker["nominal_rate_hz"] is None and tracker["samples_lost"] is None
    assert tracker["arrival_stalls"] == 0 and [s["clock"] for s in tracker["streams"]] == ["arrival", "arrival"]


def test_the_mvn_suit_gives_foot_skating_per_foot_and_jitter_per_joint_group(full):
    _, out, report = full
    body = report["body"]
    assert body["available"] and body["from"] == "xsens-mvn" and body["frames"] == 240
    assert set(body["jitter_m_s3"]) == set(JITTER_GROUPS)
    assert all(v is not None and v >= 0 for v in body["jitter_m_s3"].values())
    assert set(body["foot_skating_cm"]) >= {"left", "right", "both", "contact_frames"}
    assert "jerk" in body["jitter_measure"]  # the page says which jitter measure it is
    assert "third time derivative" in "".join(parse_page(out).text)
    assert "body feet" in report["plots"]


def test_a_session_without_body_data_says_so(imu_only, tmp_path):
    report = write_session_report(imu_only, tmp_path / "r.html")
    assert report["body"]["available"] is False
    assert "no body data" in report["body"]["reason"]
    text = "".join(parse_page(tmp_path / "r.html").text)
    assert report["body"]["reason"] in text
    assert any(f["subject"] == "body" and f["severity"] == "info" for f in report["findings"])


def test_a_killed_recorders_file_is_reported_as_recovered(imu_only, tmp_path):
    cut = tmp_path / "killed.mcap"
    data = imu_only.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    report = write_session_report(cut, tmp_path / "killed.html")
    assert report["session"]["recovered"] is True
    first = report["findings"][0]
    assert first["severity"] in ("error", "warning")
    assert any("not finished" in f["text"] for f in report["findings"])


# ---- the command line ---------------------------------------------------------------------------------
def test_cli_inspect_with_report_exits_0_and_prints_the_report_in_its_json(imu_only, tmp_path, capsys):
    out = tmp_path / "report.html"
    assert cli.main(["inspect", str(imu_only), "--report", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["report"]["html"] == str(out) and out.is_file()
    assert printed["report"]["devices"]["imu"]["samples"] == printed["devices"]["imu"]["samples"] == 300


def test_cli_refuses_a_report_name_that_is_not_html(imu_only, tmp_path, capsys):
    assert cli.main(["inspect", str(imu_only), "--report", str(tmp_path / "report.json")]) == 2
    assert "HTML" in capsys.readouterr().err
    assert not (tmp_path / "report.json").exists()


# ---- the pure measures ----------------------------------------------------------------------------------
def test_a_ms_rounded_60_hz_device_clock_has_no_gaps_and_its_true_period():
    device = np.array([round(i * 1000 / 60) * MS for i in range(600)], dtype=np.int64)
    timing = stream_timing("suit", device, device + 5 * MS)
    assert (timing.gaps, timing.lost, timing.clock_steps) == (0, 0, 0)
    assert timing.period_s == pytest.approx(1 / 60, rel=1e-3)


def test_lost_samples_are_counted_from_whole_periods_on_the_device_clock():
    kept = [i for i in range(100) if i not in (10, 11, 12, 50)]
    device = np.array(kept, dtype=np.int64) * 4 * MS
    timing = device_timing({"a": (device, device + 2 * MS)})
    assert (timing.gaps, timing.lost, timing.nominal_rate_hz) == (2, 4, pytest.approx(250.0))
    assert timing.longest_interval_ms == pytest.approx(16.0)


def test_a_device_clock_jump_forward_is_a_clock_step_not_a_gap():
    session = np.arange(200, dtype=np.int64) * 10 * MS
    device = session.copy()
    device[100:] += 30 * 10**9  # the device clock jumps 30 s; the session saw 10 ms pass
    timing = stream_timing("a", device, session)
    assert (timing.gaps, timing.lost, timing.clock_steps) == (0, 0, 1)


def test_without_a_device_clock_a_stall_is_reported_but_no_loss_claimed():
    arrival = np.repeat(np.arange(100, dtype=np.int64) * 20 * MS, 2)  # bundles of two every 20 ms
    arrival[100:] += 200 * MS  # one stall of 220 ms
    timing = device_timing({"s0": (None, arrival)})
    assert (timing.stalls, timing.lost, timing.nominal_rate_hz) == (1, None, None)


def test_clock_series_reads_the_fitted_offset_against_the_first_sample_in_ms():
    first = -1_717_243_199_005 * MS  # a calendar clock's offset: huge, the series is small
    updates = [{"offset_ns": first, "offset_now_ns": first + 2 * MS, "session_time_ns": 1 * 10**9,
                "first_device_ns": 7, "first_offset_ns": first},
               {"offset_ns": first, "offset_now_ns": first - 3 * MS, "session_time_ns": 2 * 10**9},
               {"offset_ns": 0, "drift_ppm": 0.0, "device_clock": False, "session_time_ns": 3 * 10**9}]
    times, offsets = clock_series(updates, 7, first)
    assert times.tolist() == [1.0, 2.0] and offsets.tolist() == [2.0, -3.0]


@pytest.mark.parametrize("drift, severity", [(35.0, "info"), (-150.0, "warning"), (20_000.0, "error")])
def test_clock_drift_findings_grade_by_a_crystals_tolerance(drift, severity):
    findings = device_findings("w", {"samples": 10, "clock": {"drift_ppm": drift}}, device_timing({}))
    drift_findings = [f for f in findings if "drift" in f.text]
    assert len(drift_findings) == 1 and drift_findings[0].severity == severity
    assert drift_findings[0].text.startswith(f"w: clock drift {drift:.0f} ppm")


def test_a_session_clock_slower_than_the_device_clock_is_a_rate_finding_unless_lost_samples_explain_it():
    device = np.arange(1000, dtype=np.int64) * 10 * MS
    stretched = device_timing({"a": (device, device * 11 // 10)})  # 10 % more session time: 90.9 Hz measured
    findings = device_findings("d", {"samples": 1000, "rate_hz": 999 / 10.989}, stretched)
    assert [f.severity for f in findings if "samples/s" in f.text] == ["warning"]
    kept = np.delete(device, np.arange(100, 190))  # 90 samples lost, the clocks agree
    gapped = device_timing({"a": (kept, kept)})
    findings = device_findings("d", {"samples": 910, "rate_hz": 909 / 9.99}, gapped)
    assert not [f for f in findings if "samples/s" in f.text] and gapped.lost == 90


def test_a_link_dropout_mid_recording_is_a_warning_and_one_after_the_last_sample_is_not():
    info = {"samples": 10, "last_s": 2.0}
    findings = device_findings("d", info, device_timing({}), link_events=[(10**9, "silent"), (3 * 10**9, "silent"),
                                                                         (0, "connected")])
    assert [(f.severity, f.text) for f in findings] == [
        ("warning", "d: link silent at 1.0 s, in the middle of the recording"),
        ("info", "d: link silent at 3.0 s, after its last sample")]


def test_foot_skating_per_foot_on_a_hand_made_slide():
    frames = 3
    joints = np.zeros((frames, 24, 3))
    left = [SMPL_JOINTS.index("left_ankle"), SMPL_JOINTS.index("left_foot")]
    joints[:, left, 0] = np.array([-0.01, 0.0, 0.01])[:, None]  # the planted left foot slides 2 cm
    contacts = np.ones((frames, len(FOOT_CONTACTS)), bool)
    skating = foot_skating_by_foot(joints, contacts, np.arange(frames) / 30)
    # left: |x - mean| = 1, 0, 1 cm for heel and toe -> 2/3 cm; right still; both: 4 cm over 12 points
    assert skating["left"] == pytest.approx(2 / 3, abs=0.01) and skating["right"] == 0.0
    assert skating["both"] == pytest.approx(1 / 3, abs=0.01)
    assert skating["contact_frames"] == dict.fromkeys(FOOT_CONTACTS, frames)
    assert foot_skating_by_foot(joints, np.zeros_like(contacts), np.arange(frames) / 30)["both"] is None


def test_jitter_per_group_is_the_jerk_of_that_groups_joints_only():
    t = np.linspace(0.0, 1.0, 31)
    joints = np.zeros((len(t), 24, 3))
    for name in JITTER_GROUPS["left leg"]:
        joints[:, SMPL_JOINTS.index(name), 2] = t ** 3  # third derivative 6 m/s^3 everywhere
    jitter = jitter_by_group(joints, t)
    assert jitter["left leg"] == pytest.approx(6.0, rel=1e-6)
    assert all(v == pytest.approx(0.0, abs=1e-6) for g, v in jitter.items() if g != "left leg")


def test_the_header_names_the_subject_once_with_its_measurements():
    from jobs.session_report import _header

    summary = {"metadata": {"session": {"subject": "P01"}, "subject": {"name": "P01", "height_m": "1.78", "shoe_m": ""}}}
    assert _header(summary)["subject"] == "P01 height_m=1.78"
