"""BVH (Biovision Hierarchy) files: reading and writing the text.

Layout: ``HIERARCHY``, then ``ROOT name { OFFSET x y z  CHANNELS n names...  JOINT ... | End Site
{ OFFSET x y z } }``, then ``MOTION``, ``Frames: F``, ``Frame Time: s`` and F lines of channel
values in the order the channels are declared (joints depth first). Tokens are whitespace
separated, so tabs, CRLF, blank lines and braces on a keyword's line are all accepted.

The take in memory, its rotation convention and its unit and up-axis changes are body/rig.py's
(Bvh, BvhJoint); this module is the text.

Errors in a file raise core.errors.InputError naming the file and the line; nothing is returned
from a file that did not read completely. ``write_bvh`` writes a temporary file and renames it.
"""
from __future__ import annotations

import io
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from body.rig import MAX_CHANNELS_PER_JOINT, POSITION_CHANNELS, ROTATION_CHANNELS, Bvh, BvhJoint
from core.errors import InputError, UsageError
from core.files import atomic_output

DEFAULT_PRECISION = 6  # decimals written: 1e-6 deg and 1e-6 file units, far below any capture noise
# Separators that end a token in the MOTION block (space, tab, LF, VT, FF, CR), as a byte lookup table.
_IS_WHITESPACE = np.zeros(256, dtype=bool)
_IS_WHITESPACE[[32, 9, 10, 11, 12, 13]] = True


# ---- reading -----------------------------------------------------------------------------------
class _Tokens:
    """The hierarchy's tokens with their 1-based line numbers, read front to back."""

    def __init__(self, path: Path, tokens: list[tuple[str, int]], end_line: int):
        self.path, self.tokens, self.pos, self.end_line = path, tokens, 0, end_line

    def error(self, line: int, message: str) -> InputError:
        return InputError(f"{self.path}:{line}: {message}")

    def peek(self) -> str | None:
        return self.tokens[self.pos][0] if self.pos < len(self.tokens) else None

    def line(self) -> int:
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else self.end_line

    def take(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.tokens):
            raise self.error(self.end_line, f"hierarchy ends early: expected {what}")
        tok = self.tokens[self.pos]
        self.pos += 1
        return tok

    def expect(self, keyword: str) -> int:
        tok, line = self.take(f"'{keyword}'")
        if tok != keyword:
            raise self.error(line, f"expected '{keyword}', found {tok!r}")
        return line

    def number(self, what: str) -> float:
        tok, line = self.take(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(line, f"{what}: {tok!r} is not a number") from None
        if not np.isfinite(value):
            raise self.error(line, f"{what} is {tok!r}: values must be finite")
        return value


def _parse_offset(tk: _Tokens) -> np.ndarray:
    tk.expect("OFFSET")
    return np.array([tk.number("OFFSET value") for _ in range(3)])


def _parse_channels(tk: _Tokens, joint: str) -> tuple[str, ...]:
    if tk.peek() != "CHANNELS":
        raise tk.error(tk.line(), f"joint {joint!r} has no CHANNELS line (found {tk.peek()!r})")
    line = tk.expect("CHANNELS")
    count_tok, _ = tk.take("channel count")
    if not count_tok.isdigit() or int(count_tok) > MAX_CHANNELS_PER_JOINT:
        raise tk.error(line, f"joint {joint!r}: channel count {count_tok!r} is not 0..{MAX_CHANNELS_PER_JOINT}")
    channels = []
    for _ in range(int(count_tok)):
        name, name_line = tk.take(f"{count_tok} channel names for joint {joint!r}")
        if name not in POSITION_CHANNELS and name not in ROTATION_CHANNELS:
            raise tk.error(name_line, f"joint {joint!r}: {name!r} is not a BVH channel "
                                      f"(CHANNELS says {count_tok}; is a name missing?)")
        if name in channels:
            raise tk.error(name_line, f"joint {joint!r}: channel {name} appears twice")
        channels.append(name)
    return tuple(channels)


def _parse_joint(tk: _Tokens, joints: list[BvhJoint], parent: int) -> None:
    name, name_line = tk.take("a joint name")
    if name in ("{", "}"):
        raise tk.error(name_line, "a joint needs a name before its '{'")
    if any(j.name == name for j in joints):
        raise tk.error(name_line, f"joint name {name!r} is used twice")
    open_line = tk.expect("{")
    offset = _parse_offset(tk)
    channels = _parse_channels(tk, name)
    index = len(joints)
    joints.append(BvhJoint(name=name, parent=parent, offset=offset, channels=channels))
    end_site = None
    while True:
        tok = tk.peek()
        if tok is None:
            raise tk.error(tk.end_line, f"hierarchy ends inside joint {name!r} (opened on line {open_line})")
        tok, line = tk.take("'JOINT', 'End Site' or '}'")
        if tok == "}":
            break
        if tok == "JOINT":
            _parse_joint(tk, joints, index)
        elif tok == "End":
            word, word_line = tk.take("'Site'")
            if word != "Site":
                raise tk.error(word_line, f"expected 'End Site', found 'End {word}'")
            if end_site is not None:
                raise tk.error(line, f"joint {name!r} has a second End Site")
            tk.expect("{")
            end_site = _parse_offset(tk)
            close_tok, close_line = tk.take("'}' closing the End Site")
            if close_tok != "}":
                raise tk.error(close_line, f"End Site of {name!r}: expected '}}', found {close_tok!r}")
        else:
            raise tk.error(line, f"inside joint {name!r}: expected 'JOINT', 'End Site' or '}}', found {tok!r}")
    if end_site is not None:
        joints[index] = replace(joints[index], end_site=end_site)


def _parse_hierarchy(path: Path, lines: list[str], motion_line: int, end_line: int) -> list[BvhJoint]:
    """Joints from the lines before index ``motion_line``; ``end_line`` is where they end (1-based)."""
    tokens = [(tok, n + 1) for n, text in enumerate(lines[:motion_line]) for tok in text.split()]
    tk = _Tokens(path, tokens, end_line=end_line)
    if tk.peek() is None and motion_line == len(lines):
        raise tk.error(end_line, "the file holds no BVH hierarchy (it is empty or blank)")
    if tk.peek() != "HIERARCHY":
        raise tk.error(tk.line(), f"a BVH file starts with HIERARCHY, not {tk.peek()!r}")
    tk.take("HIERARCHY")
    joints: list[BvhJoint] = []
    while tk.peek() is not None:
        tok, line = tk.take("ROOT")
        if tok != "ROOT":
            raise tk.error(line, f"expected ROOT or MOTION, found {tok!r}")
        _parse_joint(tk, joints, -1)
    if not joints:
        raise tk.error(tk.end_line, "the hierarchy has no ROOT")
    return joints


def _header_value(path: Path, lines: list[str], n: int, label: str) -> tuple[str, int]:
    """The value after ``label`` ("Frames:", "Frame Time:") on the next non-blank line from n."""
    while n < len(lines) and not lines[n].strip():
        n += 1
    if n >= len(lines):
        raise InputError(f"{path}:{len(lines)}: file ends before '{label}'")
    text = lines[n].strip()
    head, sep, value = text.partition(":")
    if not sep or " ".join(head.split()).lower() != label.rstrip(":").lower():
        raise InputError(f"{path}:{n + 1}: expected '{label}', found {text[:40]!r}")
    return value.strip(), n


def _token_counts(block: bytes) -> np.ndarray:
    """Number of whitespace-separated tokens on each line of ``block`` (lines split at LF)."""
    b = np.frombuffer(block, dtype=np.uint8)
    space = _IS_WHITESPACE[b]
    starts = ~space
    starts[1:] &= space[:-1]  # a token starts at a non-space byte after a space (or at byte 0)
    newlines = np.flatnonzero(b == 10)
    # Line k spans up to its LF at newlines[k]: a token's line is the number of LFs before it.
    line_of = np.searchsorted(newlines, np.flatnonzero(starts))
    return np.bincount(line_of, minlength=newlines.size + 1)


def _bad_value_line(path: Path, data_lines: list[str], first_line: int) -> InputError:
    """The slow, exact diagnosis after the fast parse failed: the first line with a bad value."""
    for k, text in enumerate(data_lines):
        for tok in text.split():
            try:
                float(tok)
            except ValueError:
                return InputError(f"{path}:{first_line + k}: {tok[:30]!r} is not a number")
    return InputError(f"{path}:{first_line}: the MOTION values could not be read as numbers")


def _fast_motion(block: str, frames: int, width: int) -> np.ndarray | None:
    """The (frames, width) values when the block is well formed, else None (then diagnose)."""
    if frames == 0 or width == 0:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an empty block warns; its shape is checked below
        try:
            # numpy's C reader checks every row's column count; blank lines are skipped.
            motion = np.loadtxt(io.StringIO(block), dtype=np.float64, comments=None, ndmin=2)
        except ValueError:
            return None
    if motion.shape != (frames, width) or not np.isfinite(motion).all():
        return None
    return motion


def _parse_motion(path: Path, lines: list[str], first: int, frames: int, width: int) -> np.ndarray:
    """Lines from index ``first`` on: ``frames`` rows of ``width`` values, blank lines ignored."""
    block_lines = lines[first:]
    block = "\n".join(block_lines)
    motion = _fast_motion(block, frames, width)
    if motion is not None:
        return motion
    # Something is off (or the block is empty): find exactly what, and on which line.
    try:
        raw = block.encode("ascii")
    except UnicodeEncodeError as exc:
        line = first + block[: exc.start].count("\n") + 1
        raise InputError(f"{path}:{line}: a non-ASCII character in the MOTION values") from None
    counts = _token_counts(raw)
    filled = np.flatnonzero(counts)  # blank lines carry no frame
    wrong = filled[counts[filled] != width]
    if wrong.size:
        k = int(wrong[0])
        raise InputError(f"{path}:{first + k + 1}: frame has {int(counts[k])} values, "
                         f"the hierarchy declares {width} channels")
    if width == 0 and filled.size == 0:
        return np.zeros((frames, 0))  # no channels: each frame is an empty line
    if filled.size != frames:
        at = first + (int(filled[frames]) if filled.size > frames else len(block_lines)) + 1
        at = min(at, len(lines))
        raise InputError(f"{path}:{at}: 'Frames: {frames}' but the file holds {filled.size} frames")
    if width == 0 or frames == 0:
        return np.zeros((frames, width))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # numpy's signal for unparsed text
        try:
            values = np.fromstring(block, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            values = None
    if values is None or values.size != frames * width:
        raise _bad_value_line(path, block_lines, first + 1)
    motion = values.reshape(frames, width)
    bad = ~np.isfinite(motion)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise InputError(f"{path}:{first + int(filled[row]) + 1}: frame {row} holds a non-finite value "
                         f"({motion[row][bad[row]][0]!r})")
    return motion  # values loadtxt refused but that read as numbers; the checks above found nothing


def parse_bvh(text: str, path: str | Path = "<bvh>") -> Bvh:
    """A Bvh from the text of a BVH file; ``path`` only names the source in error messages."""
    path = Path(path)
    lines = text.splitlines()
    motion_line = next((n for n, t in enumerate(lines) if t.split()[:1] == ["MOTION"]), None)
    if motion_line is None:
        joints = _parse_hierarchy(path, lines, len(lines), max(len(lines), 1))  # reports what the hierarchy lacks first
        raise InputError(f"{path}:{len(lines)}: file ends without a MOTION section "
                         f"(after {len(joints)} joints)")
    joints = _parse_hierarchy(path, lines, motion_line, motion_line + 1)
    rest = lines[motion_line].split()[1:]
    if rest:
        raise InputError(f"{path}:{motion_line + 1}: unexpected {rest[0]!r} after MOTION")
    frames_text, n = _header_value(path, lines, motion_line + 1, "Frames:")
    if not frames_text.isdigit():
        raise InputError(f"{path}:{n + 1}: 'Frames:' must be a whole number, not {frames_text!r}")
    time_text, n = _header_value(path, lines, n + 1, "Frame Time:")
    try:
        frame_time = float(time_text)
    except ValueError:
        frame_time = float("nan")
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise InputError(f"{path}:{n + 1}: 'Frame Time:' must be a positive number of seconds, not {time_text!r}")
    width = sum(len(j.channels) for j in joints)
    motion = _parse_motion(path, lines, n + 1, int(frames_text), width)
    return Bvh(joints=joints, frame_time_s=frame_time, motion=motion)


def read_bvh(path: str | Path) -> Bvh:
    """Read a BVH file whole; InputError naming the file and line for anything malformed."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise InputError(f"{path}:{line}: not UTF-8 text (byte 0x{data[exc.start]:02x})") from None
    return parse_bvh(text, path)


# ---- writing -----------------------------------------------------------------------------------
def _fmt(values: np.ndarray, precision: int) -> str:
    return " ".join(f"{float(v):.{precision}f}" for v in values)


def format_bvh(bvh: Bvh, *, precision: int = DEFAULT_PRECISION) -> str:
    """The text of ``bvh`` in the standard layout, tab indented, LF line ends."""
    if not isinstance(precision, int) or not 0 <= precision <= 17:
        raise UsageError(f"precision must be 0..17 decimals, not {precision!r}")
    bad_names = [j.name for j in bvh.joints if not j.name or len(j.name.split()) != 1 or j.name in "{}"]
    if bad_names:
        raise UsageError(f"joint names must be single tokens without whitespace: {bad_names}")
    children: dict[int, list[int]] = {}
    for i, j in enumerate(bvh.joints):
        children.setdefault(j.parent, []).append(i)
    out = ["HIERARCHY"]

    def emit(i: int, depth: int) -> None:
        j, pad = bvh.joints[i], "\t" * depth
        out.append(f"{pad}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {_fmt(j.offset, precision)}")
        out.append(f"{pad}\tCHANNELS {len(j.channels)}" + "".join(" " + c for c in j.channels))
        for c in children.get(i, []):
            emit(c, depth + 1)
        if j.end_site is not None:
            out.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {_fmt(j.end_site, precision)}",
                    f"{pad}\t}}"])
        out.append(pad + "}")

    # The file's channel order is depth first in joint order: writing children in index order
    # reproduces the columns only if the joints are already depth first (as read_bvh makes them).
    order = []

    def visit(i: int) -> None:
        order.append(i)
        for c in children.get(i, []):
            visit(c)

    for r in children.get(-1, []):
        visit(r)
    if order != list(range(len(bvh.joints))):
        raise UsageError("joints must be in depth-first order (each joint's subtree follows it)")
    for r in children.get(-1, []):
        emit(r, 0)
    out += ["MOTION", f"Frames: {bvh.frame_count}", f"Frame Time: {bvh.frame_time_s!r}"]
    width = bvh.motion.shape[1]
    if width:
        # One formatting call over all values: a row template repeated per frame.
        row = " ".join([f"%.{precision}f"] * width)
        body = ("\n".join([row] * bvh.frame_count) % tuple(bvh.motion.ravel().tolist())) if bvh.frame_count else ""
    else:
        body = "\n" * max(bvh.frame_count - 1, 0)
    text = "\n".join(out) + "\n"
    return text + (body + "\n" if bvh.frame_count else "")


def write_bvh(path: str | Path, bvh: Bvh, *, precision: int = DEFAULT_PRECISION) -> None:
    """Write ``bvh`` to ``path``: a temporary file beside it, renamed when complete."""
    text = format_bvh(bvh, precision=precision)
    with atomic_output(path) as handle:
        handle.write(text)
