"""The live preview's pipeline (preview.live): MVN samples to bodies, the online fusion, the refresh."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from body.skeleton import forward_kinematics, pose_to_matrices, skeleton_from_height
from body.so3 import matrices_to_axis_angle
from core.conventions import MVN_SEGMENTS, NS_PER_S
from core.errors import UsageError
from core.samples import Sample
from devices.decoding import decode_capture
from devices.registry import KINDS
from fusion.align import yaw_matrix
from fusion.sync import CONFIDENCE_THRESHOLD
from preview.live import LiveFusion, LivePreview, PreviewSettings, mvn_body_frame, play

ROOT = Path(__file__).resolve().parent.parent
MVN_STREAM = ROOT / "data" / "streams" / "xsens-mvn.pcap"
SKELETON = skeleton_from_height(1.75)


def mvn_samples() -> list[Sample]:
    """The shipped MVN stream's poses, placed on a session clock from their device time."""
    out = []
    for item in decode_capture(KINDS["xsens-mvn"], MVN_STREAM):
        if isinstance(item, Sample):
            out.append(replace(item, session_time_ns=int(item.device_time_ns) + NS_PER_S))
    return out


class RecordingView:
    """Stands in for preview.view.PreviewView: keeps every call."""

    def __init__(self):
        self.calls: list[tuple] = []

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
        return call

    def named(self, name: str) -> list[tuple]:
        return [c for c in self.calls if c[0] == name]


class QuietMonitor:
    def __init__(self):
        self.observed = 0

    def observe(self, device_id, sample, now_ns):
        self.observed += 1

    def observe_link(self, device_id, event, now_ns):
        pass

    def observe_stats(self, device_id, drops):
        pass

    def expect(self, device_id, kind, nominal_hz=None):
        pass

    def health(self, now_ns):
        return {}

    def flags(self, now_ns):
        return []


def test_mvn_sample_becomes_a_body_whose_pelvis_is_the_streamed_pelvis_segment():
    sample = mvn_samples()[10]
    frame = mvn_body_frame(sample, SKELETON)
    assert frame is not None
    np.testing.assert_allclose(frame.joints[0], sample.position[0], atol=1e-9)
    np.testing.assert_allclose(frame.segments, sample.position[:23])
    # a standing body: the head well above the feet, of about the skeleton's size
    assert 1.2 < frame.joints[15, 2] - min(frame.joints[10, 2], frame.joints[11, 2]) < 1.8


def test_a_sample_without_every_body_segment_or_with_nan_is_not_a_body():
    sample = mvn_samples()[0]
    partial = replace(sample, sensors=sample.sensors[1:], quaternion=sample.quaternion[1:], position=sample.position[1:])
    assert mvn_body_frame(partial, SKELETON) is None
    q = np.array(sample.quaternion)
    q[3, 0] = np.nan
    assert mvn_body_frame(replace(sample, quaternion=q), SKELETON) is None
    assert set(MVN_SEGMENTS) <= set(sample.sensors)


def fits_of(frames, rotation, shift, noise_m: float, seed: int = 0):
    """Kinect fits of the same body in a scene frame turned by ``rotation`` and moved by ``shift``, at
    every second frame (30 Hz), with a noisy placement."""
    rng = np.random.default_rng(seed)
    out = []
    for frame in frames[::2]:
        local = frame.local.copy()
        local[0] = rotation @ local[0]
        pelvis = rotation @ (frame.trans + SKELETON.offsets[0]) + shift
        trans = pelvis - SKELETON.offsets[0] + rng.normal(0, noise_m, 3)
        out.append((frame.time_s, matrices_to_axis_angle(local[None])[0].reshape(72), trans))
    return out


def scene_joints(frame, rotation, shift):
    return (frame.joints - frame.joints[0]) @ rotation.T + rotation @ frame.joints[0] + shift


def live_fused(frames, fits, settings):
    """Feed the frames and the fits as they would arrive (a fit once its time has come); the fused frames."""
    fusion = LiveFusion(SKELETON, settings)
    fused = []
    fit_iter = iter(fits)
    pending = next(fit_iter, None)
    for frame in frames:
        while pending is not None and pending[0] <= frame.time_s:
            fusion.add_fit(*pending)
            pending = next(fit_iter, None)
        out = fusion.add_body(frame)
        for f in out:
            assert f.time_s <= frame.time_s - settings.lag_s + 1e-6  # final only lag_s later
        fused.extend(out)
    return fusion, fused


ROTATION, SHIFT = yaw_matrix(np.array([0.6]))[0], np.array([1.0, -2.0, 0.05])


def joint_errors(fused, frames):
    by_time = {f.time_s: f for f in frames}
    return np.array([np.linalg.norm(f.joints - scene_joints(by_time[f.time_s], ROTATION, SHIFT), axis=-1).mean()
                     for f in fused])


def test_online_fusion_places_the_inertial_body_in_the_scene_and_is_lag_late():
    frames = [mvn_body_frame(s, SKELETON) for s in mvn_samples()]
    settings = PreviewSettings(fuse_hz=60.0, lag_s=0.1, align_min_s=0.5)
    fusion, fused = live_fused(frames, fits_of(frames, ROTATION, SHIFT, noise_m=0.0), settings)
    assert fusion.transform is not None
    assert len(fused) > 0.8 * (len(frames) - 0.5 * 60)  # every frame after the placement, less the lag
    assert np.median(joint_errors(fused, frames)) < 0.003  # exact fits: the fused body is the true one
    flags = [f.name for f in fusion.flags()]
    assert "fusion_waiting" in flags and "fusion_aligned" in flags


def test_online_fusion_under_kinect_noise_stays_near_the_fits_accuracy():
    """1 cm (per axis) noise on the fits' placement. The online smoother carries the offset of its first
    frames for many seconds (a property of the fixed-lag smoother, not of the preview), so over 4 s the
    fused body is held to 1.5x the fits' own error, not below it."""
    frames = [mvn_body_frame(s, SKELETON) for s in mvn_samples()]
    settings = PreviewSettings(fuse_hz=60.0, lag_s=0.1, align_min_s=0.5)
    for seed in range(3):
        fits = fits_of(frames, ROTATION, SHIFT, noise_m=0.01, seed=seed)
        by_time = {f.time_s: f for f in frames}
        fit_error = np.median([np.linalg.norm(
            np.asarray(forward_kinematics(SKELETON, pose_to_matrices(p)[None], t[None]).positions[0])
            - scene_joints(by_time[time_s], ROTATION, SHIFT), axis=-1).mean() for time_s, p, t in fits])
        _, fused = live_fused(frames, fits, settings)
        assert np.median(joint_errors(fused, frames)) < 1.5 * fit_error


def test_online_fusion_counts_a_non_finite_fit_and_does_not_use_it():
    fusion = LiveFusion(SKELETON)
    fusion.add_fit(1.0, np.full(72, np.nan), np.zeros(3))
    fusion.add_fit(1.0, np.zeros(72), np.array([0.0, np.inf, 0.0]))
    assert fusion.rejected_fits == 2 and not fusion.fits


def test_preview_refreshes_at_its_rate_whatever_the_device_rate():
    view = RecordingView()
    live = LivePreview(view, QuietMonitor(), SKELETON, PreviewSettings(refresh_hz=20.0), fuse=False)
    samples = mvn_samples()
    play(((s.device_id, s) for s in samples), live, speed=0)
    seconds = (samples[-1].session_time_ns - samples[0].session_time_ns) / NS_PER_S
    refreshes = len(view.named("device_skeleton"))
    assert abs(refreshes - (seconds * 20 + 1)) <= 2
    assert live.counts.items == len(samples)
    # the shown body is the newest sample's, retargeted lazily
    last = view.named("body")[-1]
    assert last[1][1] == "inertial"
    np.testing.assert_allclose(last[1][2][0], samples[-1].position[0], atol=1e-9)


def test_preview_settings_refuse_a_non_positive_rate():
    with pytest.raises(UsageError, match="refresh_hz"):
        PreviewSettings(refresh_hz=0)
    with pytest.raises(UsageError, match="speed"):
        play([], LivePreview(RecordingView(), QuietMonitor(), SKELETON, fuse=False), speed=-1)


class StarvedView(RecordingView):
    """A viewer that takes far longer per refresh than the devices take per sample."""

    def device_skeleton(self, *args):
        import time

        time.sleep(0.15)
        self.calls.append(("device_skeleton", args, {}))


def test_the_recorder_loses_nothing_while_the_preview_is_starved_and_the_preview_counts_what_it_missed():
    import threading
    import time

    from devices.transports import free_udp_port
    from ingest.recorder import Recorder
    from preview.live import drain_recorder
    from tests.test_recorder import MVN_RATE_HZ, MemoryWriter, mvn_frames, mvn_spec, send_paced, wait_for, wait_open

    port = free_udp_port()
    writer = MemoryWriter()
    recorder = Recorder([mvn_spec(port)], writer, preview_queue_size=16)
    view = StarvedView()
    monitor = QuietMonitor()
    live = LivePreview(view, monitor, SKELETON, PreviewSettings(refresh_hz=30.0), fuse=False)
    done = threading.Event()
    thread = threading.Thread(target=drain_recorder, args=(recorder, live, done.is_set), daemon=True)
    thread.start()
    recorder.start()
    wait_open(recorder)
    datagrams = mvn_frames(1.0)
    send_paced(datagrams, port, MVN_RATE_HZ, time.monotonic_ns())
    wait_for(lambda: recorder.devices["suit"].stats.samples == len(datagrams))
    stats = recorder.stop()
    done.set()
    thread.join(5)
    assert len(writer.samples) == len(datagrams)  # the file has every sample
    assert stats.devices["suit"]["drops"] == {}
    preview_drops = stats.devices["suit"]["preview_drops"]
    assert preview_drops > 0  # the preview could not keep up ...
    # ... and every sample was either shown, dropped and counted, or still queued
    assert monitor.observed + preview_drops + len(recorder.preview) == len(datagrams)
    shown = [c[1][2] for c in view.named("preview_stats")]
    assert shown and shown[-1] > 0  # the view shows that it dropped


def test_the_clock_check_warns_when_the_fits_clock_is_off_the_given_offset():
    """Fits stamped 0.25 s late with no --fits-offset: the check finds the 250 ms and says to restart."""
    frames = [mvn_body_frame(s, SKELETON) for s in mvn_samples()]
    late = [(t + 0.25, p, tr) for t, p, tr in fits_of(frames, ROTATION, SHIFT, noise_m=0.005)]
    settings = PreviewSettings(fuse_hz=60.0, align_min_s=0.5, sync_window_s=3.0)
    fusion, _ = live_fused(frames, late, settings)
    flags = [f for f in fusion.flags() if f.name == "sync_confidence"]
    assert flags, "no clock check ran"
    assert fusion.sync is not None and abs(fusion.sync.offset_s - 0.25) < 0.01
    assert fusion.sync.confidence >= CONFIDENCE_THRESHOLD
    assert flags[0].level == "warning" and "--fits-offset 0.2" in flags[0].text


def test_the_clock_check_is_quiet_information_when_the_fits_clock_agrees():
    frames = [mvn_body_frame(s, SKELETON) for s in mvn_samples()]
    settings = PreviewSettings(fuse_hz=60.0, align_min_s=0.5, sync_window_s=3.0)
    fusion, _ = live_fused(frames, fits_of(frames, ROTATION, SHIFT, noise_m=0.005), settings)
    flags = [f for f in fusion.flags() if f.name == "sync_confidence"]
    assert flags and flags[0].level == "info" and abs(fusion.sync.offset_s) < 0.01
