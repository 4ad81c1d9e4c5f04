"""`make demo`: every shipped device stream replayed through its real transport, recorded at once
into one session while the live preview watches it (saved as an .rrd), then inspected, with its
quality report (HTML); then the fusion pipeline on a simulated human-chair capture, fused, scored
against its truth and exported as BVH. The last lines name every file written.

The six devices play as they would live: the MVN suit and the SlimeVR tracker send UDP datagrams
to the recorder's sockets on 127.0.0.1; the MTi, the WitMotion and the BNO08x board stream into
pseudo-terminals that the recorder opens with pyserial; the Joy-Con's reports come through the
hidapi-shaped replay device. The report compares what each device sent with what the session
holds, and shows rates and clock estimates as `inspect` sees them.

The fusion part (``fuse_demo``) writes the input files a capture would give, made by the project's
own simulation (sim.capture: a person sitting down on a chair and getting up, seen by body
sensors and by a 30 Hz Kinect with its usual defects), then runs the `fuse` job on them and compares
the fused result with the simulation's ground truth.
"""
from __future__ import annotations

import json
import sys
import tempfile
import threading
import time
from pathlib import Path

from body.motion import load_motion, save_motion
from core.samples import Sample
from devices.captures import read_capture
from devices.decoding import decode_capture
from devices.registry import KINDS
from devices.replay import open_pty_replay, replay_udp
from devices.transports import free_udp_port
from fusion import metrics
from ingest.chairs import save_chair_points, save_chair_poses
from ingest.smpl_fits import save_fit_npz
from jobs.fuse import run_fuse
from jobs.record import record_session
from sim.capture import imu_in_scene, interpolate_motion, simulate_capture, sitting_motion
from sim.streams import DURATION_S, SHIPPED, stream_path

RECORD_MARGIN_S = 2.5  # recording runs this much longer than the streams, for start-up and drain
STARTUP_S = 1.0  # time for the recorder to open its sockets and ports before the UDP devices send


def _samples_in(kind_name: str, path: Path) -> int:
    return sum(isinstance(item, Sample) for item in decode_capture(KINDS[kind_name], path))


def _device_report(info: dict, sent: int | None) -> dict:
    """One device's line of the demo's recording report, from inspect's summary of the session.

    clock_offset_ms and clock_drift_ppm are the clock estimate as fitted (session = device + offset):
    for a device whose clock counts from far away (the WitMotion board's RTC date, the MTi's
    SampleTimeFine since power-up) the offset is a huge number. So the report also gives, as
    `inspect` does, device_clock_start (where the device clock stood at its first sample, as a date
    or a span) and the fitted offset relative to that first sample's own offset, at the start and
    at the end of the recording, in ms (ingest.clock.describe_device_clock): small numbers, where a
    late first sample, a drift or a jump shows.
    """
    clock = info.get("clock") or None
    return {"sent": sent, "recorded": info["samples"], "rate_hz": info["rate_hz"],
            "gaps": info["gaps"], "duplicates": info.get("duplicates", 0), "stale": info.get("stale", 0),
            "drops": info["drops"],
            "clock_offset_ms": None if clock is None else round(clock["offset_ns"] / 1e6, 3),
            "clock_drift_ppm": None if clock is None else round(clock["drift_ppm"], 2),
            "device_clock_start": info.get("device_clock_start"),
            "clock_offset_vs_first_ms": info.get("clock_offset_vs_first_ms"),
            "clock_offset_now_vs_first_ms": info.get("clock_offset_now_vs_first_ms")}


def record_demo(streams_dir: Path, out: Path, *, preview_rrd: Path | None = None) -> dict:
    """Record the shipped streams, replayed, into ``out``; with ``preview_rrd`` the live preview watches
    the recording (as `record --preview --save`) and its view is saved there."""
    streams_dir = Path(streams_dir)
    links = Path(tempfile.mkdtemp(prefix="couch-demo-"))
    specs, senders, ptys, expected = [], [], [], {}
    for spec in SHIPPED:
        kind = KINDS[spec.kind]
        path = stream_path(streams_dir, kind)
        expected[spec.kind] = _samples_in(spec.kind, path)
        if kind.transport == "udp":
            port = free_udp_port()
            specs.append(f"{spec.kind}@udp://127.0.0.1:{port}#{spec.kind}")
            senders.append((read_capture(path).records, port))
        elif kind.transport == "serial":
            pty = open_pty_replay(path.read_bytes(), kind=spec.kind, link=links / spec.kind,
                                  start=False, wait_for_reader=True)
            ptys.append(pty)
            specs.append(f"{spec.kind}@serial://{pty.path}?baud={kind.codec().DEFAULT_BAUD}#{spec.kind}")
        else:
            specs.append(f"{spec.kind}@hidreplay://{path.resolve()}#{spec.kind}")
    def run_recording(on_start=None, on_end=None) -> dict:
        """The recorder in its thread while the players play; returns record_session's summary."""
        result: dict = {}
        stop = threading.Event()

        def record() -> None:
            result["summary"] = record_session(specs, out, duration_s=DURATION_S + RECORD_MARGIN_S,
                                               subject="demo", meta={"source": "data/streams"}, stop=stop,
                                               on_start=on_start, on_end=on_end)

        recorder = threading.Thread(target=record, name="demo-recorder")
        recorder.start()
        try:
            time.sleep(STARTUP_S)
            for pty in ptys:
                pty.start()
            threads = [threading.Thread(target=replay_udp, args=(records, "127.0.0.1", port), daemon=True)
                       for records, port in senders]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
            recorder.join()
        finally:
            stop.set()
            for pty in ptys:
                pty.close()
        return result["summary"]

    if preview_rrd is None:
        summary = run_recording()
    else:
        from jobs.preview import PreviewOptions, recorded_with_preview

        summary = recorded_with_preview(PreviewOptions(save=preview_rrd), run_recording,
                                        application="couch-mocap demo")
    devices = {name: _device_report(info, expected.get(name)) for name, info in summary["devices"].items()}
    report = {"session": str(out), "duration_s": summary["duration_s"], "devices": devices,
              "all_samples_recorded": all(d["sent"] == d["recorded"] for d in devices.values()),
              "recovered": summary["recovered"], "problems": summary["problems"]}
    if "preview" in summary:
        report["preview"] = summary["preview"]
    return report


FUSE_DEMO_S = 30.0  # seconds of simulated capture


def write_demo_capture(folder: Path, duration_s: float = FUSE_DEMO_S, seed: int = 0):
    """The files of a simulated capture in ``folder``: inertial.npz (a Motion on the inertial clock),
    kinect_fits.npz (flat SMPL fits), chair_poses.npz, chair.ply (points on the chair). Returns the
    capture (sim.capture.SimulatedCapture) for its ground truth."""
    folder.mkdir(parents=True, exist_ok=True)
    capture = simulate_capture(sitting_motion(duration_s, 60.0, seed=seed), seed=seed)
    save_motion(capture.imu, folder / "inertial.npz")
    save_fit_npz(capture.fits, folder / "kinect_fits.npz")
    save_chair_poses(capture.chair_poses, folder / "chair_poses.npz")
    save_chair_points(capture.chair_mesh_points, folder / "chair.ply")
    return capture


def fuse_demo(folder: Path) -> dict:
    """Simulate a capture into ``folder``, fuse it with the `fuse` job, score it against the truth."""
    folder = Path(folder)
    capture = write_demo_capture(folder)
    summary = run_fuse(folder / "inertial.npz", folder / "kinect_fits.npz", folder / "fused.npz",
                       folder / "fuse_report.json", chair=folder / "chair.ply", chair_poses=folder / "chair_poses.npz",
                       progress=False)
    fused = load_motion(folder / "fused.npz")
    truth = interpolate_motion(capture.truth, fused.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    inertial = imu_in_scene(capture)
    kinect = capture.fits.to_motion(capture.skeleton)
    at_k = interpolate_motion(capture.truth, kinect.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    at_i = interpolate_motion(capture.truth, inertial.time.clip(capture.truth.time[0], capture.truth.time[-1]))
    error = {
        "fused": metrics.mpjpe_cm(fused.joints, truth.joints),
        "inertial_input": metrics.mpjpe_cm(inertial.joints, at_i.joints),
        "kinect_input": metrics.mpjpe_cm(kinect.joints, at_k.joints, kinect.valid),
    }
    return {"folder": str(folder), "fused": summary["written"], "report": summary["report"],
            "plots": summary["plots"], "time_offset_s": summary["time_offset_s"],
            "true_time_offset_s": capture.true_time_offset_s,
            "mean_joint_error_cm_vs_truth": {k: round(v, 2) for k, v in error.items()},
            "foot_skating_cm": summary["foot_skating_cm"]}


def run(args) -> int:
    from jobs.convert import convert_file
    from jobs.session_report import write_session_report

    args.out.parent.mkdir(parents=True, exist_ok=True)
    rrd = args.out.with_suffix(".rrd")
    html = args.out.with_suffix(".html")
    report = {"recording": record_demo(args.streams, args.out, preview_rrd=rrd)}
    quality = write_session_report(args.out, html)
    report["session_report"] = {"html": str(html), "findings": quality.get("findings")}
    report["fusion"] = fuse_demo(args.out.parent / "demo-fusion")
    fused = Path(report["fusion"]["fused"])
    bvh = fused.with_suffix(".bvh")
    convert_file(fused, bvh)
    report["files"] = {"session": str(args.out), "preview": str(rrd), "session_report": str(html),
                       "fused": str(fused), "fuse_report": report["fusion"]["report"],
                       "fuse_plots": report["fusion"]["plots"], "exported_bvh": str(bvh)}
    print(json.dumps(report, indent=2))
    print("\nfiles written:", file=sys.stderr)
    for name, path in report["files"].items():
        print(f"  {name}: {path}", file=sys.stderr)
    print(f"open the preview with: rerun {rrd}", file=sys.stderr)
    return 0 if report["recording"]["all_samples_recorded"] else 1
