"""Xsens MT Manager text exports (.txt / .csv) -> arrays per quantity in SI, and xbus-like Samples.

An export is a few comment lines starting with "//" ("// Start Time: ...", "// Update Rate: 100.0Hz",
"// Scenario: ...", "// Firmware Version: ...": kept as ``header``, "key: value"), then one row of
column names and one row per sample. Cells are separated by tabs, commas, semicolons or spaces (the
separator is sniffed from the column-name row); empty cells mean "not in this packet".

Columns read (any subset, any order; others are kept raw in ``extra``):
- PacketCounter, SampleTimeFine (100 us ticks, as in the Xbus protocol)
- Acc_X/Y/Z m/s^2, FreeAcc_E/N/U m/s^2 (ENU world), Gyr_X/Y/Z, Mag_X/Y/Z (Xsens normalised units)
- orientation: Quat_q0..q3 (w, x, y, z), or Mat[i][j] (row i, column j of R, v_ENU = R v_sensor), or
  Roll/Pitch/Yaw in degrees, R = Rz(yaw) Ry(pitch) Rx(roll) as the Xbus protocol defines them
- Temperature degC, Pressure Pa, StatusWord
Gyr is what the device sends, rad/s; an export whose column names carry a unit ("Gyr_X (deg/s)") or a
caller who knows the export was set to deg/s (``gyro_unit="deg/s"``) gets it converted.

Errors: InputError naming the file and line (bad number, ragged row, NaN, a non-unit quaternion);
nothing is returned half-read.

As a convert input (``cli.py convert export.txt out.csv``): one sensor's orientation is no body (it
has no segment and no calibration), so the export becomes a plain per-sample CSV
(``write_sensor_csv``): ``time`` (s from the first row: SampleTimeFine, else PacketCounter over the
header's Update Rate, else the row index over it), then the groups the export has, in this order:
``qw, qx, qy, qz`` (orientation in ENU, whichever form the export used), ``acc_x..z`` (m/s^2),
``gyr_x..z`` (rad/s), ``mag_x..z`` (the export's units). A row without a group's values leaves
those cells empty.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from core.conventions import DEG, NS_PER_S, QUATERNION_NORM_TOLERANCE
from core.errors import InputError, UsageError
from core.files import atomic_output
from core.rotations import matrix_to_quat, quat_from_euler
from core.samples import Sample

KIND = "xbus"  # the Samples are those an Xbus device would have given
SENSORS = ("mti",)
SAMPLE_TIME_FINE_NS = NS_PER_S // 10_000  # SampleTimeFine counts 100 us ticks (shared/data/real README)
SEPARATORS = ("\t", ";", ",", " ")  # sniff order: the most specific first
VECTORS = {  # result field -> column names
    "acceleration": ("Acc_X", "Acc_Y", "Acc_Z"),
    "free_acceleration": ("FreeAcc_E", "FreeAcc_N", "FreeAcc_U"),
    "rate_of_turn": ("Gyr_X", "Gyr_Y", "Gyr_Z"),
    "magnetic_field": ("Mag_X", "Mag_Y", "Mag_Z"),
}
QUAT_COLUMNS = ("Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3")
MATRIX_COLUMNS = tuple(f"Mat[{i}][{j}]" for i in (1, 2, 3) for j in (1, 2, 3))
EULER_COLUMNS = ("Roll", "Pitch", "Yaw")
SCALARS = {"temperature": "Temperature", "pressure": "Pressure"}
INTEGERS = {"packet_counter": "PacketCounter", "sample_time_fine": "SampleTimeFine", "status_word": "StatusWord"}
GYRO_UNITS = {"rad/s": 1.0, "deg/s": DEG}
_UNIT = re.compile(r"^(?P<name>[^\s(\[]+(?:\[\d\]\[\d\])?)\s*[(\[](?P<unit>[^)\]]+)[)\]]$")


@dataclass(frozen=True)
class MtManagerExport:
    """T rows. Arrays are (T, 3) / (T, 4) / (T,) float64 with NaN where a row had no value for that
    quantity (a row either has all of a vector's cells or none); None where the column is absent."""

    path: Path
    header: Mapping[str, str]
    columns: tuple[str, ...]
    packet_counter: np.ndarray | None = None  # (T,) float (NaN where empty), integer values
    sample_time_fine: np.ndarray | None = None
    status_word: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    free_acceleration: np.ndarray | None = None
    rate_of_turn: np.ndarray | None = None  # rad/s
    magnetic_field: np.ndarray | None = None
    quaternion: np.ndarray | None = None  # (T, 4) w x y z, from whichever orientation columns exist
    orientation_source: str = ""  # "quaternion", "matrix", "euler" or ""
    temperature: np.ndarray | None = None  # degC
    pressure: np.ndarray | None = None  # Pa
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)

    @property
    def row_count(self) -> int:
        return len(next(iter(self._arrays().values()), ()))

    @property
    def update_rate_hz(self) -> float | None:
        m = re.match(r"\s*([0-9.]+)", self.header.get("Update Rate", ""))
        return float(m.group(1)) if m else None

    def _arrays(self) -> dict[str, np.ndarray]:
        names = ("packet_counter", "sample_time_fine", "acceleration", "free_acceleration", "rate_of_turn",
                 "magnetic_field", "quaternion", "temperature", "pressure", "status_word")
        out = {n: getattr(self, n) for n in names if getattr(self, n) is not None}
        return {**out, **self.extra}

    def to_samples(self, device_id: str = "") -> list[Sample]:
        """One xbus Sample per row, as devices/xbus.py's decoder would emit for that packet.

        counter: PacketCounter unwrapped across its 65536 wrap (the row index without the column);
        device_time_ns: SampleTimeFine unwrapped across its u32 wrap, None without the column."""
        t = self.row_count
        counter = _unwrap(self.packet_counter, 1 << 16) if self.packet_counter is not None else np.arange(t)
        ticks = _unwrap(self.sample_time_fine, 1 << 32) if self.sample_time_fine is not None else None
        samples = []
        for i in range(t):
            def row(a):
                return None if a is None or np.isnan(a[i]).any() else a[i].reshape(1, -1)

            extras = {}
            for name in ("packet_counter", "sample_time_fine", "status_word"):
                a = getattr(self, name)
                if a is not None and not np.isnan(a[i]):
                    extras[name] = int(a[i])
            for name, key in (("temperature", "temperature"), ("pressure", "baro_pressure")):
                a = getattr(self, name)
                if a is not None and not np.isnan(a[i]):
                    extras[key] = float(a[i])
            samples.append(Sample(
                device_kind=KIND, device_id=device_id, counter=int(counter[i]),
                device_time_ns=None if ticks is None else int(ticks[i]) * SAMPLE_TIME_FINE_NS,
                sensors=SENSORS, message="MTData2", quaternion=row(self.quaternion),
                acceleration=row(self.acceleration), free_acceleration=row(self.free_acceleration),
                rate_of_turn=row(self.rate_of_turn), magnetic_field=row(self.magnetic_field), extras=extras))
        return samples


def _unwrap(raw: np.ndarray, modulus: int) -> np.ndarray:
    """Raw wrapping counter values (NaN: absent, carried forward) -> monotonic integers."""
    values = raw.copy()
    present = ~np.isnan(values)
    if not present.any():
        return np.arange(values.shape[0])
    idx = np.where(present, np.arange(values.shape[0]), 0)
    np.maximum.accumulate(idx, out=idx)
    values = values[idx]
    values[: np.argmax(present)] = values[np.argmax(present)]
    steps = np.diff(values, prepend=values[0])
    wraps = np.cumsum(steps < -(modulus // 2))  # a big backward step is a wrap, not a reset
    return (values + wraps * modulus).astype(np.int64)


# ---- parsing ------------------------------------------------------------------------------------
def sniff_separator(line: str) -> str:
    for sep in SEPARATORS:
        if sep in line.strip():
            return sep
    return SEPARATORS[0]  # one column: any separator splits it the same


def _split(line: str, sep: str) -> list[str]:
    return line.split() if sep == " " else [c.strip() for c in line.rstrip("\r\n").split(sep)]


def load_mtmanager(path: str | Path, *, gyro_unit: str | None = None) -> MtManagerExport:
    """Read an MT Manager export; gyro_unit "rad/s" or "deg/s" overrides what the file states."""
    path = Path(path)
    if gyro_unit is not None and gyro_unit not in GYRO_UNITS:
        raise UsageError(f"gyro_unit must be one of {', '.join(GYRO_UNITS)}, not {gyro_unit!r}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read as text ({exc})") from None
    lines = text.splitlines()
    header: dict[str, str] = {}
    n = 0
    while n < len(lines) and (lines[n].lstrip().startswith("//") or not lines[n].strip()):
        body = lines[n].lstrip()[2:].strip()
        if ":" in body:
            key, value = body.split(":", 1)
            header[key.strip()] = value.strip()
        n += 1
    if n == len(lines):
        raise InputError(f"{path}: no column-name row after the header")
    sep = sniff_separator(lines[n])
    raw_names = _split(lines[n], sep)
    names, units = [], {}
    for raw in raw_names:
        m = _UNIT.match(raw)
        name = m.group("name") if m else raw
        if m:
            units[name] = m.group("unit").strip()
        names.append(name)
    if len(set(names)) != len(names) or "" in names:
        raise InputError(f"{path}:{n + 1}: column names are empty or repeated: {raw_names}")
    rows = []
    for k in range(n + 1, len(lines)):
        line = lines[k]
        if not line.strip() or line.lstrip().startswith("//"):
            continue
        cells = _split(line, sep)
        if len(cells) != len(names):
            raise InputError(f"{path}:{k + 1}: {len(cells)} cells, the header names {len(names)} columns")
        values = []
        for name, cell in zip(names, cells):
            if cell == "":
                values.append(np.nan)
                continue
            try:
                v = float(cell)
            except ValueError:
                raise InputError(f"{path}:{k + 1}: column {name}: {cell!r} is not a number") from None
            if not np.isfinite(v):
                raise InputError(f"{path}:{k + 1}: column {name}: {cell!r} is not a finite number")
            values.append(v)
        rows.append((k + 1, values))
    data = np.array([v for _, v in rows], dtype=np.float64).reshape(len(rows), len(names))
    line_of = np.array([ln for ln, _ in rows], dtype=np.int64)
    col = {name: data[:, i] for i, name in enumerate(names)}
    used: set[str] = set()

    def group(columns: tuple[str, ...]) -> np.ndarray | None:
        present = [c in col for c in columns]
        if not any(present):
            return None
        if not all(present):
            missing = [c for c, p in zip(columns, present) if not p]
            raise InputError(f"{path}:{n + 1}: columns {', '.join(missing)} missing beside the others of their group")
        used.update(columns)
        a = np.stack([col[c] for c in columns], axis=1)
        partial = np.isnan(a).any(axis=1) & ~np.isnan(a).all(axis=1)
        if partial.any():
            raise InputError(f"{path}:{line_of[np.argmax(partial)]}: {', '.join(columns)} are only partly filled")
        return a

    out: dict = {}
    for fname, columns in VECTORS.items():
        out[fname] = group(columns)
    scale = GYRO_UNITS[gyro_unit] if gyro_unit else _gyro_scale(units, path)
    if out["rate_of_turn"] is not None:
        out["rate_of_turn"] = out["rate_of_turn"] * scale
    quat, source = _orientation(group, path, line_of)
    for fname, cname in {**SCALARS, **INTEGERS}.items():
        if cname in col:
            used.add(cname)
            out[fname] = col[cname]
    extra = {name: col[name] for name in names if name not in used}
    return MtManagerExport(path=path, header=header, columns=tuple(names), quaternion=quat,
                           orientation_source=source, extra=extra, **out)


def _gyro_scale(units: dict[str, str], path: Path) -> float:
    unit = units.get("Gyr_X")
    if unit is None:
        return 1.0  # Xsens sends rate of turn in rad/s and MT Manager exports it as sent
    key = unit.lower().replace("°", "deg").replace(" ", "")
    if key not in GYRO_UNITS:
        raise InputError(f"{path}: Gyr unit {unit!r} is not one of {', '.join(GYRO_UNITS)}")
    return GYRO_UNITS[key]


def _orientation(group, path: Path, line_of: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The quaternion from the first orientation group present: quaternion, matrix, Euler."""
    q = group(QUAT_COLUMNS)
    if q is not None:
        norm = np.linalg.norm(q, axis=1)
        bad = ~np.isnan(norm) & (np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE)
        if bad.any():
            raise InputError(f"{path}:{line_of[np.argmax(bad)]}: quaternion norm {norm[np.argmax(bad)]:.4f} is not 1")
        return q / norm[:, None], "quaternion"
    m = group(MATRIX_COLUMNS)
    if m is not None:
        r = m.reshape(-1, 3, 3)
        err = np.abs(r @ r.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
        bad = ~np.isnan(err) & (err > QUATERNION_NORM_TOLERANCE)  # the quaternion's tolerance, for R R^T
        if bad.any():
            raise InputError(f"{path}:{line_of[np.argmax(bad)]}: Mat[][] is not a rotation matrix")
        return _rows_with(m, lambda a: matrix_to_quat(a.reshape(-1, 3, 3))), "matrix"
    e = group(EULER_COLUMNS)
    if e is not None:
        # R = Rz(yaw) Ry(pitch) Rx(roll): intrinsic Z-Y'-X'' with angles (yaw, pitch, roll)
        return _rows_with(e, lambda a: quat_from_euler("ZYX", a[:, ::-1] * DEG)), "euler"
    return None, ""


def _rows_with(a: np.ndarray, convert) -> np.ndarray:
    out = np.full((a.shape[0], 4), np.nan)
    ok = ~np.isnan(a).any(axis=1)
    if ok.any():
        out[ok] = convert(a[ok])
    return out


# ---- the export as a per-sample CSV ----------------------------------------------------------------
SENSOR_CSV_GROUPS = (  # (export field, CSV column names)
    ("quaternion", ("qw", "qx", "qy", "qz")),
    ("acceleration", ("acc_x", "acc_y", "acc_z")),
    ("rate_of_turn", ("gyr_x", "gyr_y", "gyr_z")),
    ("magnetic_field", ("mag_x", "mag_y", "mag_z")),
)
SENSOR_CSV_PRECISION = 9  # decimals: as ingest/csv_export.py


def sample_times_s(export: MtManagerExport) -> np.ndarray:
    """(T,) seconds from the first row: SampleTimeFine (100 us ticks, unwrapped), else PacketCounter
    (unwrapped) over the header's Update Rate, else the row index over it; InputError without any."""
    t = export.row_count
    if export.sample_time_fine is not None and not np.isnan(export.sample_time_fine).all():
        ticks = _unwrap(export.sample_time_fine, 1 << 32)
        return (ticks - ticks[0]) * (SAMPLE_TIME_FINE_NS / NS_PER_S)
    rate = export.update_rate_hz
    if rate is None or rate <= 0:
        raise InputError(f"{export.path}: no SampleTimeFine column and no '// Update Rate' header: "
                         "the rows have no time")
    if export.packet_counter is not None and not np.isnan(export.packet_counter).all():
        counter = _unwrap(export.packet_counter, 1 << 16)
        return (counter - counter[0]) / rate
    return np.arange(t) / rate


def sensor_table(export: MtManagerExport) -> tuple[list[str], np.ndarray]:
    """(header, (T, 1 + 4 + 3 k) values with NaN where a row lacks a group) of ``write_sensor_csv``."""
    names, columns = ["time"], [sample_times_s(export)[:, None]]
    for field_name, labels in SENSOR_CSV_GROUPS:
        values = getattr(export, field_name)
        if values is not None:
            names += labels
            columns.append(values)
    if len(columns) == 1:
        raise InputError(f"{export.path}: no orientation, Acc, Gyr or Mag columns to write")
    return names, np.concatenate(columns, axis=1)


def write_sensor_csv(export: MtManagerExport, path: str | Path) -> int:
    """Write the export's samples as a plain CSV (module docstring) atomically; returns the row count."""
    names, table = sensor_table(export)
    with atomic_output(path) as out:
        out.write(",".join(names) + "\n")
        for row in table:
            out.write(",".join("" if np.isnan(v) else f"{v:.{SENSOR_CSV_PRECISION}f}" for v in row) + "\n")
    return int(table.shape[0])
