"""Kinect SMPL fits arriving while the session records: over UDP as JSON lines, or as a folder the
fitter writes frame by frame. Both give ``FitFrame``s to the preview.

JSON lines over UDP
-------------------
One datagram holds one or more lines (separated by ``\\n``; ``\\r\\n`` and blank lines are fine), each
one JSON object, UTF-8::

    {"t": 12.345, "pose": [72 floats], "trans": [3 floats], "betas": [10 floats]}

- ``t``: the frame's time in session seconds (the recording's clock, as Sample.session_time_ns / 1e9).
- ``pose``: 72 SMPL axis-angle values, radians (24 joints x 3, SMPL_JOINTS order, root first).
- ``trans``: the root translation, metres, in the world of the fits.
- ``betas``: the shape, 1 to MAX_BETAS values; optional: a line without it keeps the last betas the
  source received (none yet: an empty array). Other keys are ignored.

A line is never split across datagrams. Bad lines are skipped, never raised on, and counted by
reason in ``FitLineDecoder.rejected``: "not_utf8", "not_json", "not_object", "missing_key" (no t,
pose or trans), "not_numeric" (a value that is not a number, or a list of numbers), "wrong_length"
(pose not 72, trans not 3, betas not 1..MAX_BETAS values) and "not_finite" (NaN or infinity).

Folder written by the fitter
----------------------------
BEHAVE's layout, as ingest.smpl_fits reads it: ``<seq>/t<sec>.<ms>/person/fit<NN>/person_fit.pkl``.
FitFolderWatcher.poll() returns the frames whose file appeared since the last poll. Their time_s
is the frame folder's time (the clock the fitter names its frames by; placing it on the session
clock is the sync's job). A file that does not load yet may be half written: it is read again at
the next polls, and counted corrupt in ``rejected`` only once its size and modification time stayed
the same across two polls and it is at least ``min_age_s`` old. SMPL+H poses (156) are reduced to
SMPL's 72 as body.motion.smplh_to_smpl does.
"""
from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import numpy as np

from body.motion import SMPL_POSE_DIM, SMPLH_POSE_DIM, smplh_to_smpl
from core.conventions import NS_PER_S
from core.errors import DeviceError, InputError, UsageError
from devices.transports import UDP_LOCALHOST, UdpTransport
from ingest.smpl_fits import FIT_FILES, FIT_FOLDER, MAX_BETAS, PERSON_DIR, read_fit_file, frame_time

log = logging.getLogger("preview.fits_source")

DEFAULT_QUEUE_SIZE = 256  # frames held for a slow poll(): about 8 s of a 30 Hz Kinect
RECEIVE_STEP_S = 0.05  # the receiver thread's read time-out: bounds how late close() is noticed
DEFAULT_MIN_AGE_S = 1.0  # a fitter writes a ~1 KB pickle far faster; a file this old that fails is corrupt
TRANS_DIM = 3


@dataclass(frozen=True)
class FitFrame:
    """One SMPL fit of the person. time_s: seconds (see the module docstring for which clock);
    poses (72,) axis-angle rad; trans (3,) m; betas (B,) (B = 0: no shape received yet);
    source: where it came from (a file, or udp://HOST:PORT)."""

    time_s: float
    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    source: str


class _Rejected(Exception):
    """A bad line: ``reason`` is the key counted in FitLineDecoder.rejected."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def _number(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Rejected("not_numeric", f"{key} is not a number")
    number = float(value)
    if not math.isfinite(number):
        raise _Rejected("not_finite", f"{key} is not finite")
    return number


def _numbers(value: object, key: str, lengths: range) -> np.ndarray:
    if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
        raise _Rejected("not_numeric", f"{key} is not a list of numbers")
    if len(value) not in lengths:
        raise _Rejected("wrong_length", f"{key} has {len(value)} values, expected {lengths.start}"
                        + (f"..{lengths.stop - 1}" if len(lengths) > 1 else ""))
    array = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise _Rejected("not_finite", f"{key} has a non-finite value at index {int(np.argmax(~np.isfinite(array)))}")
    array.flags.writeable = False
    return array


class FitLineDecoder:
    """Sans-I/O: datagrams of JSON lines in, FitFrames out (the format is in the module docstring).

    rejected: Counter of bad lines by reason; last_rejection: the latest one's sentence; frames: good
    lines decoded. Never raises on data.
    """

    def __init__(self, source: str = "udp") -> None:
        self.source = source
        self.rejected: Counter = Counter()
        self.last_rejection: str | None = None
        self.frames = 0
        self._betas = np.zeros(0)
        self._betas.flags.writeable = False

    def feed(self, datagram: bytes) -> list[FitFrame]:
        out = []
        for raw in datagram.split(b"\n"):
            if not raw.strip():
                continue
            try:
                out.append(self._frame(raw))
            except _Rejected as bad:
                self.rejected[bad.reason] += 1
                self.last_rejection = f"{self.source}: line rejected ({bad.reason}): {bad}"
                if self.rejected[bad.reason] <= 3:
                    log.debug("%s", self.last_rejection)
        self.frames += len(out)
        return out

    def _frame(self, raw: bytes) -> FitFrame:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _Rejected("not_utf8", f"byte {exc.start} is not UTF-8") from None
        try:
            line = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise _Rejected("not_json", f"not a JSON line ({exc})") from None
        if not isinstance(line, dict):
            raise _Rejected("not_object", f"a JSON {type(line).__name__}, not an object")
        missing = [k for k in ("t", "pose", "trans") if k not in line]
        if missing:
            raise _Rejected("missing_key", f"no {', '.join(missing)}")
        t = _number(line["t"], "t")
        pose = _numbers(line["pose"], "pose", range(SMPL_POSE_DIM, SMPL_POSE_DIM + 1))
        trans = _numbers(line["trans"], "trans", range(TRANS_DIM, TRANS_DIM + 1))
        if "betas" in line:
            self._betas = _numbers(line["betas"], "betas", range(1, MAX_BETAS + 1))
        return FitFrame(t, pose, trans, self._betas, self.source)


class UdpFitSource:
    """Receives fit lines on UDP ``host``:``port`` (port 0: a free one, see ``.port``) in a thread.

    poll() returns the frames received since the last poll, oldest first. The queue holds
    ``queue_size`` frames; when poll() falls behind the oldest are dropped and counted in ``dropped``.
    ``rejected`` counts bad lines by reason. ``failure`` says why the receiver stopped, if it did.
    """

    def __init__(self, host: str = UDP_LOCALHOST, port: int = 0, *, queue_size: int = DEFAULT_QUEUE_SIZE) -> None:
        if queue_size < 1:
            raise UsageError(f"queue_size must be at least 1, got {queue_size}")
        self._transport = UdpTransport(host, port)
        self._transport.open()  # DeviceError naming the port when it cannot listen
        self.host, self.port = self._transport.local_address
        self.source = f"udp://{self.host}:{self.port}"
        self.decoder = FitLineDecoder(self.source)
        self.dropped = 0
        self.failure: str | None = None
        self._frames: deque[FitFrame] = deque()
        self._capacity = queue_size
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name=f"fits-{self.port}", daemon=True)
        self._thread.start()

    @property
    def rejected(self) -> Counter:
        with self._lock:
            return Counter(self.decoder.rejected)

    def _receive(self) -> None:
        try:
            while not self._stop.is_set():
                for datagram, _ in self._transport.read(RECEIVE_STEP_S):
                    with self._lock:  # the decoder's counts are read by other threads (rejected)
                        for frame in self.decoder.feed(datagram):
                            if len(self._frames) >= self._capacity:
                                self._frames.popleft()
                                self.dropped += 1
                            self._frames.append(frame)
        except DeviceError as exc:
            self.failure = str(exc)
            log.error("%s: fit receiver stopped: %s", self.source, exc)

    def poll(self) -> list[FitFrame]:
        with self._lock:
            frames = list(self._frames)
            self._frames.clear()
        return frames

    def close(self) -> None:
        """Stop the receiver and release the port; safe to call twice."""
        self._stop.set()
        self._thread.join()
        self._transport.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


@dataclass(frozen=True)
class _Seen:
    """A fit file that did not load: its size and modification time when last polled."""

    size: int
    mtime_ns: int


class FitFolderWatcher:
    """The frames a fitter adds to a BEHAVE sequence folder (see the module docstring).

    fit: the run to read ("fit02"); None: per frame, the highest-numbered run whose file is there
    when the frame is first read (each frame is returned once). rejected: corrupt files skipped, by
    reason ("corrupt"); last_rejection: the latest one's sentence. The folder may not exist yet.
    """

    def __init__(self, path: str | Path, fit: str | None = None, *, min_age_s: float = DEFAULT_MIN_AGE_S) -> None:
        if fit is not None and not FIT_FOLDER.match(fit):
            raise UsageError(f"fit {fit!r} is not a fit<NN> folder name")
        if min_age_s < 0:
            raise UsageError(f"min_age_s must be >= 0, got {min_age_s}")
        self.path = Path(path)
        self.fit = fit
        self.min_age_s = min_age_s
        self.rejected: Counter = Counter()
        self.last_rejection: str | None = None
        self._done: set[str] = set()  # frame folders returned or rejected
        self._unloadable: dict[Path, _Seen] = {}

    def poll(self) -> list[FitFrame]:
        """The frames whose fit file is complete and was not returned before, by time."""
        try:
            entries = [(e.name, t) for e in os.scandir(self.path)
                       if e.name not in self._done and (t := frame_time(e.name)) is not None and e.is_dir()]
        except (FileNotFoundError, NotADirectoryError):
            return []  # the fitter has not created the sequence folder yet
        frames = []
        for name, t in sorted(entries, key=lambda e: e[1]):
            file = self._fit_file(self.path / name)
            if file is None:
                continue
            frame, finished = self._read(file, t)
            if frame is not None:
                frames.append(frame)
            if finished:
                self._done.add(name)
        return frames

    def _fit_file(self, folder: Path) -> Path | None:
        person = folder / PERSON_DIR
        if self.fit is not None:
            runs = [self.fit]
        else:
            try:
                runs = sorted((e.name for e in os.scandir(person) if FIT_FOLDER.match(e.name)),
                              key=lambda n: -int(FIT_FOLDER.match(n).group(1)))  # type: ignore[union-attr]
            except (FileNotFoundError, NotADirectoryError):
                return None
        for run in runs:
            for name in FIT_FILES:
                if (person / run / name).is_file():
                    return person / run / name
        return None

    def _read(self, file: Path, t: float) -> tuple[FitFrame | None, bool]:
        """(the file's frame or None, whether the frame is finished with: read, or rejected)."""
        try:
            source, pose, trans, betas = read_fit_file(file)
        except InputError as exc:
            return None, self._settled_corrupt(file, str(exc))
        self._unloadable.pop(file, None)
        if pose.shape[0] == SMPLH_POSE_DIM:
            pose = smplh_to_smpl(pose[None])[0]
        for array in (pose, trans, betas):
            array.flags.writeable = False
        return FitFrame(t, pose, trans, betas, source), True

    def _settled_corrupt(self, file: Path, message: str) -> bool:
        """Whether a file that did not load is complete, so corrupt (then counted): unchanged since
        the previous poll and min_age_s old. Otherwise it is remembered and tried again."""
        try:
            stat = file.stat()
        except OSError:  # gone again (the fitter replaces it): look afresh next time
            self._unloadable.pop(file, None)
            return False
        seen = _Seen(stat.st_size, stat.st_mtime_ns)
        before, self._unloadable[file] = self._unloadable.get(file), seen
        if before != seen or time.time_ns() - stat.st_mtime_ns < self.min_age_s * NS_PER_S:
            return False
        del self._unloadable[file]
        self.rejected["corrupt"] += 1
        self.last_rejection = message
        log.warning("skipping fit: %s", message)
        return True
