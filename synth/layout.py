"""Every feature vector the COUCH networks read and write, stated once with offsets and sizes.

The published code keeps three hand-kept copies of its layouts (the Unity exporter, the Python
trainer, the Unity runtime); here the feature builder, the trainer, the synthesis loop and the
checkpoints all import this module, so a block cannot be moved in one and not in the others.

A ``Layout`` is an ordered tuple of ``Block``s laid end to end: block i starts where block i - 1
ends. A block may be divided into named parts (itself a Layout), repeated ``count`` times (one
occurrence per joint, key or voxel): J is 22 repetitions of (position 3, forward 3, up 3, velocity
3), so ``J.velocity`` names 22 runs of 3 values and ``indices("J.velocity")`` lists all 66 of them.
Paths join block names with dots ("C.local_phases"). Sizes count float values.

The networks' layouts, from shared/docs/couch.md (the published code; its sizes in brackets):
- PoseNet input: J 264, T 91, G 117, E 2,034, I 2,048, C [104], in that order.
- Gating input: C again [104], then 13 keys x 24 phase terms = 312 [416].
- PoseNet output: posture 264, future joint positions 66, future trajectory 49, inverse
  trajectory 28, goals 117, contacts 5, phase updates 7 = 536.
- ControlNet input: joint positions 66, hand trajectories 42, local phases [14] = [122];
  output: hand trajectories 42, phase updates [14] = [56].
- ContactNet input: the 2,048 voxel values (relative to the chair); output both hands' contact
  points 6.

The one place the paper and the published code differ in a layout is the local phase
(synth.phases): the paper uses the SIGGRAPH 2020 local motion phases, a 2-D vector per hand and
key, the code a scalar ramp. The default here is the paper's ("starke"), so the phase blocks are
twice as wide as published: C = 78 + 13 x 2 x 2 = 130, the gating input 442, the ControlNet input
66 + 42 + 28 = 136 and its output 42 + 28 = 70; the PoseNet input totals 4,684. The published sizes
(C 104, gating 416, ControlNet 122 / 56, PoseNet input 4,658) are exactly the "ramp" layouts, for
features laid out as the published code lays them out. The PoseNet output (536) is the same
in both: its 7 phase updates are the global phase's, not the hands' local phases.

Repeated records are occurrence-major, as couch.md writes them ("22 joints x (position, forward,
up, velocity)": joint 0's 12 values, then joint 1's). Where couch.md gives a size but not the order
inside a block (the 24 phase terms per key, the rings of the environment cylinder, a voxel's record
of position then occupancy), the order below is this project's, stated once here. The published code's x-z ground plane is Unity's (Y up); ours is x-y
(Z up, core.conventions).

Checkpoints store ``CouchLayouts.version`` and ``CouchLayouts.fingerprint()``; ``layouts_for`` reads
them back and refuses a checkpoint whose layout is not the one this code builds. Any change to a
layout below must bump ``LAYOUT_VERSION`` and record the new fingerprints in ``FINGERPRINTS``
(tests/test_layout.py fails until it does).
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from core.conventions import SMPL_JOINTS
from core.errors import UsageError
from synth.phases import DEFAULT_PHASE_METHOD, PHASE_METHODS, PHASE_WIDTHS

LAYOUT_VERSION = 1
# The manifest of a built features folder (`dataset build` writes it, the trainer reads it).
DATASET_MANIFEST_FORMAT = "couch-dataset-features-1"

# ---- the time window (couch.md: 13 keys over 1 s past and 1 s future) --------------------------
SERIES_FPS = 30  # the models run at 30 fps (the mocap is 60 fps)
SERIES_SAMPLES = 61  # the runtime keeps 61 samples: 1 s past, the current frame, 1 s future
KEY_STEP = 5  # a key every 5th sample: one every 1/6 s
KEY_COUNT = 13  # 6 past keys + the current one + 6 future keys
CURRENT_KEY = 6
KEY_SAMPLES = tuple(range(0, SERIES_SAMPLES, KEY_STEP))  # each key's sample in the 61-sample series
KEY_FRAME_OFFSETS = tuple(s - SERIES_SAMPLES // 2 for s in KEY_SAMPLES)  # -30, -25, ..., 0, ..., +30
KEY_TIMES_S = tuple(o / SERIES_FPS for o in KEY_FRAME_OFFSETS)  # -1.0 ... +1.0 s
FUTURE_KEYS = tuple(range(CURRENT_KEY, KEY_COUNT))  # keys 6..12: the current key and the 6 future ones
# ControlNet's input hand trajectory of key j is scaled by (12 - j) / 6 (couch.md, the published code):
# 1 at the current key falling to 0 at the last, which therefore carries nothing as published.
CONTROL_TRAJECTORY_SCALE = tuple((KEY_COUNT - 1 - j) / (KEY_COUNT - 1 - CURRENT_KEY) for j in FUTURE_KEYS)

# ---- names ---------------------------------------------------------------------------------------
BODY_JOINTS = SMPL_JOINTS[:22]  # SMPL's body without the two hand joints (the wrists carry the hands)
CONTACT_LABELS = ("pelvis", "right_wrist", "left_wrist", "right_ankle", "left_ankle")  # PoseNet's 5 contacts
HANDS = ("right_wrist", "left_wrist")  # the hand blocks' order: right, then left
STYLES = ("idle", "walk", "sit")  # T's style weights and G's action weights, in this order
ENV_LAYERS = 9  # environment cylinder: layers at heights 0, 0.25, ..., 2 m
ENV_RING_RADII_M = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)  # rings every 0.25 m (the centre has none)
ENV_RING_POINTS = (6, 13, 19, 25, 31, 38, 44, 50)  # points on each ring: 226 per layer
VOXELS_PER_AXIS = 8  # the interaction sensor: 8 x 8 x 8 cells over the chair's bounding box


@dataclass(frozen=True)
class Block:
    """A named run of ``size`` values: ``count`` occurrences of ``size / count`` values each, each
    occurrence optionally divided into ``parts`` (a Layout of that width)."""

    name: str
    size: int
    doc: str = ""
    parts: Layout | None = None
    count: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or "." in self.name:
            raise UsageError(f"a block name must be a non-empty string without dots, not {self.name!r}")
        for what in ("size", "count"):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise UsageError(f"block {self.name}: {what} must be a positive integer, not {value!r}")
        if self.size % self.count:
            raise UsageError(f"block {self.name}: {self.size} values do not split into {self.count} equal occurrences")
        if self.parts is not None:
            if not isinstance(self.parts, Layout):
                raise UsageError(f"block {self.name}: parts must be a Layout, not {type(self.parts).__name__}")
            if self.parts.total != self.width:
                raise UsageError(f"block {self.name}: its parts hold {self.parts.total} values per occurrence, "
                                 f"not {self.width}")

    @classmethod
    def repeat(cls, name: str, count: int, parts: Layout, doc: str = "") -> Block:
        """``count`` occurrences of ``parts``, laid end to end (occurrence-major)."""
        return cls(name, count * parts.total, doc, parts, count)

    @classmethod
    def group(cls, name: str, parts: Layout, doc: str = "") -> Block:
        """One occurrence of ``parts`` under a name."""
        return cls(name, parts.total, doc, parts, 1)

    @property
    def width(self) -> int:
        """Values per occurrence."""
        return self.size // self.count


@dataclass(frozen=True)
class Layout:
    """An ordered tuple of blocks laid end to end, with lookups by name or dotted path."""

    name: str
    blocks: tuple[Block, ...]
    _offsets: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    # path -> _walk's result and path -> indices (read-only): the run time looks the same paths up
    # every frame, and a layout never changes
    _walks: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _indices: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _parts: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    # the path sets synth.features.lay_out has seen write every index exactly once: which indices a
    # set writes depends on its paths alone, so the count is made once per set
    complete_path_sets: set = field(default_factory=set, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        blocks = tuple(self.blocks)
        if not blocks or not all(isinstance(b, Block) for b in blocks):
            raise UsageError(f"layout {self.name}: blocks must be a non-empty sequence of Block")
        offset = 0
        for b in blocks:
            if b.name in self._offsets:
                raise UsageError(f"layout {self.name}: block name {b.name} appears twice")
            self._offsets[b.name] = (offset, b)
            offset += b.size
        object.__setattr__(self, "blocks", blocks)

    # ---- lookups -----------------------------------------------------------------------------------
    @property
    def total(self) -> int:
        """Values in the whole vector."""
        return sum(b.size for b in self.blocks)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.blocks)

    def __contains__(self, path: str) -> bool:
        try:
            self._walk(path)
        except UsageError:
            return False
        return True

    def _walk(self, path: str) -> tuple[int, Block, str | None]:
        """(offset of the first occurrence, block, the repeated ancestor's path or None)."""
        found = self._walks.get(path) if isinstance(path, str) else None
        if found is None:
            found = self._walks[path] = self._walk_uncached(path)
        return found

    def _walk_uncached(self, path: str) -> tuple[int, Block, str | None]:
        if not isinstance(path, str) or not path:
            raise UsageError(f"a block path must be a non-empty string, not {path!r}")
        layout, offset, repeated, names = self, 0, None, path.split(".")
        for i, name in enumerate(names):
            if layout is None:
                raise UsageError(f"{'.'.join(names[:i])} in layout {self.name} has no parts, so no {name}")
            if name not in layout._offsets:
                raise UsageError(f"layout {layout.name} has no block {name} (it has {', '.join(layout.names)})")
            start, block = layout._offsets[name]
            offset += start
            if i < len(names) - 1 and block.count > 1 and repeated is None:
                repeated = ".".join(names[:i + 1])
            layout = block.parts
        return offset, block, repeated

    def sub_layout(self, name: str) -> Layout:
        """The top-level block ``name`` as a layout of its own (its paths keep the name), one object
        per name: the run time lays a block out every frame, and its lookups are memoised per layout."""
        found = self._parts.get(name)
        if found is None:
            found = self._parts[name] = Layout(f"{self.name}: {name}", (self._walk(name)[1],))
        return found

    def block(self, path: str) -> Block:
        """The block at a dotted path."""
        return self._walk(path)[1]

    def offset(self, path: str) -> int:
        """Index of the first value of the block at ``path``, which must occur once in the vector."""
        offset, _, repeated = self._walk(path)
        if repeated is not None:
            raise UsageError(f"{path} occurs {self._occurrences(path)} times (once in each occurrence of "
                             f"{repeated}): use indices({path!r})")
        return offset

    def size(self, path: str) -> int:
        """Values in the block at ``path`` (all its own occurrences, where it repeats)."""
        return self._walk(path)[1].size

    def slice(self, path: str) -> slice:
        """The block at ``path`` as a slice of the vector (for blocks that occur once)."""
        start = self.offset(path)
        return slice(start, start + self.size(path))

    def _occurrences(self, path: str) -> int:
        return self.indices(path).size // self.size(path)

    def indices(self, path: str) -> np.ndarray:
        """(n,) every index of the vector that the block at ``path`` covers, ascending; for a part of
        a repeated block, its values in every occurrence (``indices("J.velocity")``: 22 x 3). The
        array is shared between calls and read-only."""
        found = self._indices.get(path) if isinstance(path, str) else None
        if found is None:
            found = self._indices[path] = self._indices_uncached(path)
            found.setflags(write=False)
        return found

    def _indices_uncached(self, path: str) -> np.ndarray:
        self._walk(path)  # one error message for a bad path
        starts, layout, names = np.zeros(1, dtype=np.int64), self, path.split(".")
        for i, name in enumerate(names):
            start, block = layout._offsets[name]
            starts = starts + start
            if i < len(names) - 1:
                if block.count > 1:
                    starts = (starts[:, None] + block.width * np.arange(block.count)).ravel()
                layout = block.parts
        return (starts[:, None] + np.arange(block.size)).ravel()

    # ---- slicing helpers ---------------------------------------------------------------------------
    def _check(self, x) -> np.ndarray:
        x = np.asarray(x) if not hasattr(x, "shape") else x
        if x.ndim < 1 or x.shape[-1] != self.total:
            raise UsageError(f"layout {self.name} needs (..., {self.total}) features, not {tuple(x.shape)}")
        return x

    def take(self, x, path: str):
        """(..., total) -> (..., size) the values of the block at ``path`` (numpy or torch; a view when
        the block occurs once, a gathered copy where it spans the occurrences of a repeated parent)."""
        x = self._check(x)
        offset, block, repeated = self._walk(path)
        if repeated is None:
            return x[..., offset:offset + block.size]
        index = self.indices(path)
        return x[..., index if isinstance(x, np.ndarray) else index.copy()]  # torch wants writable indices

    def view(self, x, path: str):
        """(..., total) -> (..., rows, width): the block at ``path`` with one row per occurrence, its
        own and its repeated ancestors' (J -> (..., 22, 12), J.velocity -> (..., 22, 3),
        C.local_phases -> (..., 13, 4)); a block that occurs once comes back as (..., 1, size)."""
        block = self.block(path)
        part = self.take(x, path)
        return part.reshape(*part.shape[:-1], part.shape[-1] // block.width, block.width)

    def split(self, x) -> dict:
        """(..., total) -> {top-level block name: (..., size)}, views in layout order."""
        x = self._check(x)
        return {name: x[..., start:start + b.size] for name, (start, b) in self._offsets.items()}

    def join(self, parts: Mapping[str, np.ndarray]) -> np.ndarray:
        """{top-level block name: (..., size)} -> (..., total) numpy, in layout order; every block must
        be given, with its size, and nothing else."""
        missing = [n for n in self.names if n not in parts]
        extra = [n for n in parts if n not in self._offsets]
        if missing or extra:
            raise UsageError(f"layout {self.name}: join needs exactly its blocks; missing {missing or 'none'}, "
                             f"unknown {extra or 'none'}")
        arrays = [np.asarray(parts[n]) for n in self.names]
        for b, a in zip(self.blocks, arrays):
            if a.ndim < 1 or a.shape[-1] != b.size:
                raise UsageError(f"layout {self.name}: block {b.name} needs (..., {b.size}) values, not {a.shape}")
            if a.shape[:-1] != arrays[0].shape[:-1]:
                raise UsageError(f"layout {self.name}: block {b.name} has leading shape {a.shape[:-1]}, block "
                                 f"{self.names[0]} {arrays[0].shape[:-1]}")
        return np.concatenate(arrays, axis=-1)

    # ---- description ------------------------------------------------------------------------------
    def rows(self) -> tuple[tuple[str, int, int, int], ...]:
        """(path, offset of the first occurrence, size per occurrence, occurrences) of every block and
        part, depth first: the table the README and a checkpoint's description print."""
        out = []

        def walk(layout: Layout, prefix: str, base: int, times: int) -> None:
            for b in layout.blocks:
                start = base + layout._offsets[b.name][0]
                out.append((prefix + b.name, start, b.size, times))
                if b.parts is not None:
                    walk(b.parts, prefix + b.name + ".", start, times * b.count)

        walk(self, "", 0, 1)
        return tuple(out)

    def describe(self) -> str:
        """A plain-text table of ``rows()`` (offsets of a repeated part are its first occurrence)."""
        lines = [f"{self.name}: {self.total} values"]
        lines += [f"  {off:5d}  {size:5d}{f' x {n}' if n > 1 else ''}  {path}" for path, off, size, n in self.rows()]
        return "\n".join(lines)

    def fingerprint(self) -> str:
        """sha256 of the layout's names, offsets and sizes (docs excluded): equal iff the vector is laid
        out the same."""
        text = self.name + "\n" + "\n".join(f"{p} {o} {s} {n}" for p, o, s, n in self.rows())
        return hashlib.sha256(text.encode()).hexdigest()


# ---- building blocks -------------------------------------------------------------------------------
def _leaves(name: str, *blocks: tuple[str, int, str]) -> Layout:
    return Layout(name, tuple(Block(n, s, d) for n, s, d in blocks))


JOINT = _leaves(
    "joint",
    ("position", 3, "joint position, m, root frame"),
    ("forward", 3, "the joint's forward axis, root frame"),
    ("up", 3, "the joint's up axis, root frame"),
    ("velocity", 3, "joint velocity, m/s, root frame"),
)
TRAJECTORY_KEY = _leaves(
    "trajectory key",
    ("position", 2, "the root's ground-plane position, m, in the current root frame"),
    ("direction", 2, "the root's ground-plane forward direction, unit, current root frame"),
    ("styles", 3, "style weights idle, walk, sit"),
)
GOAL_KEY = _leaves(
    "goal key",
    ("position", 3, "goal position, m, current root frame"),
    ("direction", 3, "goal forward direction, current root frame"),
    ("actions", 3, "action weights idle, walk, sit"),
)
INVERSE_KEY = _leaves(
    "inverse trajectory key",
    ("position", 2, "the root's ground-plane position relative to the goal, m"),
    ("direction", 2, "the root's ground-plane direction relative to the goal"),
)
VOXEL = _leaves(
    "voxel",
    ("position", 3, "the cell centre, m (PoseNet: relative to the root; ContactNet: to the chair)"),
    ("occupancy", 1, "1 - (distance to the closest surface point) / (longest cell edge); 0 off the chair"),
)
ENV_LAYER = Layout("environment layer", tuple(
    Block(f"ring{i + 1}", n, f"{n} points at radius {r} m, each 1 - distance / 0.177 m sphere radius")
    for i, (r, n) in enumerate(zip(ENV_RING_RADII_M, ENV_RING_POINTS))))
# The 24 gating terms of one key (couch.md: "style and action values times sin/cos of the global
# phase, actions also times root-goal distance and angle"); the order inside a key is this project's.
PHASE_TERMS_KEY = _leaves(
    "phase terms key",
    ("styles", 6, "the 3 style weights x (sin, cos) of the global phase"),
    ("actions", 6, "the 3 goal action weights x (sin, cos)"),
    ("actions_distance", 6, "the 3 action weights x root-goal distance x (sin, cos)"),
    ("actions_angle", 6, "the 3 action weights x root-goal angle x (sin, cos)"),
)
CONTACTS = _leaves("contacts", *((n, 1, f"{n} contact, 0..1") for n in CONTACT_LABELS))


def _hands(name: str, keys: int, what: str) -> Layout:
    """Per hand (right, then left) ``keys`` keys of a 3-D point."""
    return Layout(name, tuple(Block(h.split("_")[0], 3 * keys, f"{what}, {h}, per key (x, y, z)", None, keys)
                              for h in HANDS))


def _hand_phases(name: str, keys: int, width: int, what: str) -> Block:
    """``keys`` keys x (right, left) local phases of ``width`` values (2: sin, cos; 1: the ramp)."""
    per_key = Layout(f"{name} key", tuple(Block(h.split("_")[0], width, f"{what}, {h}") for h in HANDS))
    return Block.repeat(name, keys, per_key, f"{keys} keys x (right, left) x {width}: {what}")


def _control(phases: str) -> Block:
    width = PHASE_WIDTHS[phases]
    return Block.group("C", Layout("hand control", (
        Block.group("hand_points", _hands(
            "hand points", KEY_COUNT, "the hand point in its target's frame, m; 0 without a target")),
        _hand_phases("local_phases", KEY_COUNT, width, "the hand's local phase"),
    )), "per hand and key the hand relative to its contact, then the hands' local phases")


@dataclass(frozen=True)
class CouchLayouts:
    """The layouts of one local phase representation (``phases``: "starke" or "ramp")."""

    phases: str
    posenet_input: Layout
    gating_input: Layout
    posenet_output: Layout
    controlnet_input: Layout
    controlnet_output: Layout
    contactnet_input: Layout
    contactnet_output: Layout

    @property
    def version(self) -> str:
        """The feature-layout version a checkpoint stores, e.g. "couch-layout-1-starke"."""
        return f"couch-layout-{LAYOUT_VERSION}-{self.phases}"

    @property
    def all(self) -> dict[str, Layout]:
        return {name: getattr(self, name) for name in LAYOUT_NAMES}

    def fingerprint(self) -> str:
        """sha256 over every layout's fingerprint, in LAYOUT_NAMES order."""
        text = "\n".join(f"{name} {layout.fingerprint()}" for name, layout in self.all.items())
        return hashlib.sha256(text.encode()).hexdigest()

    def encoder_slices(self) -> dict[str, slice]:
        """PoseNet's input encoders and the contiguous run of its input each reads (ENCODER_INPUTS)."""
        out = {}
        for encoder, names in ENCODER_INPUTS.items():
            parts = [self.posenet_input.slice(n) for n in names]
            if any(a.stop != b.start for a, b in pairwise(parts)):
                raise UsageError(f"encoder {encoder} reads {', '.join(names)}, which are not adjacent in the input")
            out[encoder] = slice(parts[0].start, parts[-1].stop)
        return out


LAYOUT_NAMES = ("posenet_input", "gating_input", "posenet_output", "controlnet_input", "controlnet_output",
                "contactnet_input", "contactnet_output")
# PoseNet's input encoders (couch.md: 355 -> 512 for J and T together, 117, 2,034, 2,048, C).
ENCODER_INPUTS = {"JT": ("J", "T"), "G": ("G",), "E": ("E",), "I": ("I",), "C": ("C",)}
# The published code's sizes (couch.md), which the "ramp" layouts reproduce.
PUBLISHED_SIZES = {"J": 264, "T": 91, "G": 117, "E": 2034, "I": 2048, "C": 104, "gating_input": 416,
                   "posenet_output": 536, "controlnet_input": 122, "controlnet_output": 56}


def couch_layouts(phases: str = DEFAULT_PHASE_METHOD) -> CouchLayouts:
    """The COUCH networks' layouts for a local phase representation: "starke" (the default, the
    paper's 2-D local motion phases) or "ramp" (the published code's scalar, its published sizes)."""
    if phases not in PHASE_METHODS:
        raise UsageError(f"phases must be one of {', '.join(PHASE_METHODS)}, not {phases!r}")
    width = PHASE_WIDTHS[phases]
    control = _control(phases)
    futures = len(FUTURE_KEYS)
    posenet_input = Layout(f"PoseNet input ({phases})", (
        Block.repeat("J", len(BODY_JOINTS), JOINT, "per body joint (BODY_JOINTS) its position, axes and velocity"),
        Block.repeat("T", KEY_COUNT, TRAJECTORY_KEY, "the root trajectory over the 13 keys"),
        Block.repeat("G", KEY_COUNT, GOAL_KEY, "the goal over the 13 keys"),
        Block.repeat("E", ENV_LAYERS, ENV_LAYER, "environment occupancy on a cylinder around the root, per layer"),
        Block.repeat("I", VOXELS_PER_AXIS ** 3, VOXEL, "the interaction voxels around the chair, relative to the root"),
        control,
    ))
    gating_input = Layout(f"gating input ({phases})", (
        control,
        Block.repeat("phase_terms", KEY_COUNT, PHASE_TERMS_KEY, "per key, the global phase times styles and actions"),
    ))
    posenet_output = Layout("PoseNet output", (
        Block.repeat("posture", len(BODY_JOINTS), JOINT, "the next posture, in the current root frame"),
        Block("future_joint_positions", 3 * len(BODY_JOINTS),
              "joint positions 1 s ahead relative to the root, per joint (x, y, z)", None, len(BODY_JOINTS)),
        Block.repeat("future_trajectory", futures, TRAJECTORY_KEY, "trajectory keys 6-12"),
        Block.repeat("inverse_trajectory", futures, INVERSE_KEY, "7 keys of the root relative to the goal"),
        Block.repeat("goals", KEY_COUNT, GOAL_KEY, "the updated goal over the 13 keys"),
        Block.group("contacts", CONTACTS, "the 5 contact labels"),
        Block("phase_updates", futures, "the global phase's advance to keys 6-12", None, futures),
    ))
    trajectory = "(hand point - target), keys 6-12, scaled by CONTROL_TRAJECTORY_SCALE"
    controlnet_input = Layout(f"ControlNet input ({phases})", (
        Block("joint_positions", 3 * len(BODY_JOINTS), "body joint positions, m, root frame, per joint (x, y, z)",
              None, len(BODY_JOINTS)),
        Block.group("hand_trajectories", _hands("hand trajectories", futures, trajectory)),
        _hand_phases("local_phases", futures, width, "the hand's local phase at keys 6-12"),
    ))
    controlnet_output = Layout(f"ControlNet output ({phases})", (
        Block.group("hand_trajectories", _hands(
            "next hand trajectories", futures, "(hand point - target) at t + 1/30 s, keys 6-12")),
        _hand_phases("phase_updates", futures, width, "the hand's local phase update at keys 6-12"),
    ))
    contactnet_input = Layout("ContactNet input", (
        Block.repeat("I", VOXELS_PER_AXIS ** 3, VOXEL, "the interaction voxels, relative to the chair"),
    ))
    contactnet_output = Layout("ContactNet output", (
        Block.group("targets", _hands("contact targets", 1, "the hand's contact point in the chair-centre frame, "
                                      "m; 0 = no contact")),
    ))
    return CouchLayouts(phases, posenet_input, gating_input, posenet_output, controlnet_input, controlnet_output,
                        contactnet_input, contactnet_output)


# The fingerprint of every version this code can read: a layout change that does not bump
# LAYOUT_VERSION and record its fingerprints here fails tests/test_layout.py.
FINGERPRINTS = {
    "couch-layout-1-starke": "64fea0644ca2c33463589be19cac8444bd3d9e9ae07b9244a8bdb1bdd9c4b1ae",
    "couch-layout-1-ramp": "3d300fcd37746257a4e0c7f904724053a29a8313b8d43e78ca116761c6a242d4",
}


def layouts_for(version: str, fingerprint: str | None = None) -> CouchLayouts:
    """The layouts a checkpoint was trained with, from its stored version (and fingerprint): refused
    when this code does not build that version or builds it differently."""
    prefix = f"couch-layout-{LAYOUT_VERSION}-"
    if not isinstance(version, str) or not version.startswith(prefix) or version[len(prefix):] not in PHASE_METHODS:
        raise UsageError(f"feature layout {version!r} is not one this code builds "
                         f"({', '.join(prefix + p for p in PHASE_METHODS)})")
    layouts = couch_layouts(version[len(prefix):])
    if fingerprint is not None and fingerprint != layouts.fingerprint():
        raise UsageError(f"feature layout {version} was stored with fingerprint {fingerprint[:12]}..., this code "
                         f"lays it out as {layouts.fingerprint()[:12]}...: the layout changed without a version bump")
    return layouts
