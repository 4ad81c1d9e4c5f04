"""PNG plots of a fuse run, written beside its report: what a user checks before trusting the result.

- ``<report>_sync.png``: the summed joint angular speed of both inputs on the Kinect clock after the
  time offset (the peaks must line up);
- ``<report>_feet.png``: the four foot joints' distance from their contact targets and their heights,
  inertial (aligned) vs fused, contact frames shaded;
- ``<report>_trajectory.png``: the pelvis seen from above, inertial (aligned), Kinect and fused;
- ``<report>_deviation.png``: per-frame mean joint distance of the fused motion from each input.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from body.contacts import contact_points
from core.conventions import FOOT_CONTACTS
from core.files import atomic_output


def _figure(rows: int = 1, cols: int = 1, height: float = 3.2):
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on a capture server
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, cols, figsize=(10, height * rows), squeeze=False)
    return plt, fig, axes


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    with atomic_output(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=100)
    plt.close(fig)
    return path


def _shade(ax, time: np.ndarray, flags: np.ndarray, color: str = "0.9") -> None:
    from fusion.metrics import contact_runs

    for a, b in contact_runs(flags):
        ax.axvspan(time[a], time[b - 1], color=color, lw=0)


def write_plots(result, report_path: str | Path, imu_time: np.ndarray | None = None,
                imu_speed: np.ndarray | None = None, kinect_time: np.ndarray | None = None,
                kinect_speed: np.ndarray | None = None) -> list[str]:
    """Write the plots for a fusion.fuse.FuseResult; returns the files written."""
    report_path = Path(report_path)
    stem = report_path.with_suffix("")
    trace = result.trace
    fused = result.motion.joints
    t = trace.time
    written: list[Path] = []

    if imu_speed is not None and kinect_speed is not None:
        plt, fig, axes = _figure()
        ax = axes[0, 0]
        ax.plot(result.sync.to_kinect(imu_time), imu_speed, lw=0.8, label="inertial (shifted by the offset)")
        ax.plot(kinect_time, kinect_speed, lw=0.8, label="Kinect fits")
        ax.set_xlabel("Kinect clock (s)")
        ax.set_ylabel("summed joint angular speed (rad/s)")
        ax.set_title(f"time offset {result.sync.offset_s:+.4f} s, confidence {result.sync.confidence:.2f}")
        ax.legend(loc="upper right")
        written.append(_save(plt, fig, Path(f"{stem}_sync.png")))

    plt, fig, axes = _figure(2, 1)
    before = contact_points(trace.inertial_joints)
    after = contact_points(fused)
    targets = trace.foot_targets
    for k, name in enumerate(FOOT_CONTACTS):
        line = axes[0, 0].plot(t, np.linalg.norm(after[:, k] - targets[:, k], axis=-1) * 100, lw=0.8, label=f"{name} fused")
        axes[0, 0].plot(t, np.linalg.norm(before[:, k] - targets[:, k], axis=-1) * 100, lw=0.6, ls=":",
                        color=line[0].get_color(), label=f"{name} inertial")
        axes[1, 0].plot(t, after[:, k, 2], lw=0.8, color=line[0].get_color(), label=name)
    _shade(axes[1, 0], t, trace.contacts.any(1))
    axes[0, 0].set_ylabel("distance from contact target (cm)")
    axes[0, 0].legend(ncol=4, fontsize="small")
    axes[1, 0].set_ylabel("fused height (m)")
    axes[1, 0].set_xlabel("Kinect clock (s); shaded: a contact flag is on")
    written.append(_save(plt, fig, Path(f"{stem}_feet.png")))

    plt, fig, axes = _figure(1, 1, height=6)
    ax = axes[0, 0]
    ax.plot(trace.inertial_joints[:, 0, 0], trace.inertial_joints[:, 0, 1], lw=0.8, label="inertial (aligned)")
    ax.plot(trace.kinect_joints[:, 0, 0], trace.kinect_joints[:, 0, 1], ".", ms=2, label="Kinect fits")
    ax.plot(fused[:, 0, 0], fused[:, 0, 1], lw=1.0, label="fused")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("scene x (m)")
    ax.set_ylabel("scene y (m)")
    ax.set_title("pelvis from above")
    ax.legend()
    written.append(_save(plt, fig, Path(f"{stem}_trajectory.png")))

    plt, fig, axes = _figure()
    ax = axes[0, 0]
    ax.plot(t, np.linalg.norm(fused - trace.inertial_joints, axis=-1).mean(1) * 100, lw=0.8, label="from inertial")
    ax.plot(t, np.linalg.norm(fused - trace.kinect_joints, axis=-1).mean(1) * 100, lw=0.8, label="from Kinect")
    _shade(ax, t, ~trace.kinect_ok, color="mistyrose")
    ax.set_xlabel("Kinect clock (s); shaded red: no Kinect fit")
    ax.set_ylabel("mean joint distance (cm)")
    ax.legend()
    written.append(_save(plt, fig, Path(f"{stem}_deviation.png")))
    return [str(p) for p in written]
