"""File helpers at the I/O edge: outputs that are never left half-written, npz files without pickles."""
from __future__ import annotations

import hashlib
import os
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from core.errors import InputError, UsageError


@contextmanager
def atomic_output(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Write ``path`` through a temporary file beside it, fsync()ed and renamed over it at the end.

    A failure (an exception in the block, a full disk) removes the temporary file: ``path`` keeps
    its old content or stays absent, never half-written. Text modes use UTF-8 and "\\n" newlines.
    Failing to create the file at all is the caller's error (UsageError naming it).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    text = "b" not in mode
    try:
        handle = open(tmp, mode, encoding="utf-8" if text else None, newline="\n" if text else None)
    except OSError as error:
        raise UsageError(f"cannot write {path}: {error.strerror or error}") from None
    try:
        with handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_npz(path: str | Path, what: str = "npz", *, keys=None, missing_hint: str = "") -> dict[str, np.ndarray]:
    """Every array of an npz file (or only ``keys``: the others are not decompressed), read with pickles
    refused; InputError naming the file otherwise, and naming the keys it lacks (then ``missing_hint``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            if keys is None:
                return {key: npz[key] for key in npz.files}
            missing = [key for key in keys if key not in npz.files]
            if missing:
                raise InputError(f"{path}: lacks the arrays {', '.join(missing)}{missing_hint}")
            return {key: npz[key] for key in keys}
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable {what} without pickles ({exc})") from None


def finite_floats(arrays, key: str, where: str, error: type[Exception] = InputError) -> np.ndarray:
    """``arrays[key]`` as float64; else ``error`` naming ``where``, the key and the first bad frame."""
    try:
        values = np.array(arrays[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{where}: key {key!r} is not numeric") from None
    bad = ~np.isfinite(values)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0]) if values.ndim else 0
        raise error(f"{where}: key {key!r} has a non-finite value at frame {frame}")
    return values


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes, read in 1 MB pieces (a dataset's stats.npz for a checkpoint's
    provenance, a batch's inputs for its manifest); InputError naming the file when it cannot be read."""
    path = Path(path)
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as handle:
            for chunk in iter(lambda: handle.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as error:
        raise InputError(f"{path}: cannot read it ({error.strerror or error})") from None
    return digest.hexdigest()
