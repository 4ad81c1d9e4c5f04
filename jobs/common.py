"""What several jobs share: KEY=VALUE options and telling a session file from a capture."""
from __future__ import annotations

from pathlib import Path

from core.errors import InputError, UsageError
from ingest.session import MCAP_MAGIC


def key_values(pairs: list[str], option: str) -> dict[str, str]:
    """Repeated KEY=VALUE option values as a dict; UsageError naming ``option`` for anything else."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"{option} takes KEY=VALUE, not {pair!r}")
        out[key] = value
    return out


def key_floats(pairs: list[str], option: str, what: str = "a number") -> dict[str, float]:
    """Repeated KEY=NUMBER option values as a dict of floats; UsageError naming ``option`` and the key."""
    out = {}
    for key, value in key_values(pairs, option).items():
        try:
            out[key] = float(value)
        except ValueError:
            raise UsageError(f"{option} {key} takes {what}, not {value!r}") from None
    return out


def is_session(path: Path) -> bool:
    """Whether ``path`` starts like an MCAP session file."""
    try:
        with open(path, "rb") as handle:
            return handle.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError as error:
        raise InputError(f"cannot read {path}: {error.strerror}") from None
