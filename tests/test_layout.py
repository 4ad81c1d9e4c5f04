"""Feature layouts (synth.layout) against the sizes shared/docs/couch.md reports for the published code.

The "ramp" layouts must reproduce every published number (J 264, T 91, G 117, E 2,034, I 2,048,
C 104, gating 416, PoseNet output 536, ControlNet 122 / 56); the default "starke" layouts differ
only where the 2-D local phases are twice as wide as the scalar ramp.
"""
from __future__ import annotations

import numpy as np
import pytest

from core.conventions import SMPL_JOINTS
from core.errors import UsageError
from synth.layout import (
    BODY_JOINTS,
    CONTACT_LABELS,
    CONTROL_TRAJECTORY_SCALE,
    CURRENT_KEY,
    ENV_RING_POINTS,
    FINGERPRINTS,
    FUTURE_KEYS,
    KEY_COUNT,
    KEY_FRAME_OFFSETS,
    KEY_SAMPLES,
    KEY_TIMES_S,
    LAYOUT_NAMES,
    PUBLISHED_SIZES,
    SERIES_SAMPLES,
    Block,
    Layout,
    couch_layouts,
    layouts_for,
)
from synth.phases import DEFAULT_PHASE_METHOD, PHASE_METHODS, local_phases


@pytest.fixture(params=PHASE_METHODS)
def layouts(request):
    return couch_layouts(request.param)


def test_published_sizes_are_the_ramp_layouts():
    ramp = couch_layouts("ramp")
    pose = ramp.posenet_input
    assert pose.names == ("J", "T", "G", "E", "I", "C")
    for name in ("J", "T", "G", "E", "I", "C"):
        assert pose.size(name) == PUBLISHED_SIZES[name], name
    assert pose.total == 264 + 91 + 117 + 2034 + 2048 + 104 == 4658
    assert ramp.gating_input.total == PUBLISHED_SIZES["gating_input"] == 104 + 312
    assert ramp.posenet_output.total == PUBLISHED_SIZES["posenet_output"] == 264 + 66 + 49 + 28 + 117 + 5 + 7
    assert ramp.controlnet_input.total == PUBLISHED_SIZES["controlnet_input"] == 66 + 42 + 14
    assert ramp.controlnet_output.total == PUBLISHED_SIZES["controlnet_output"] == 42 + 14
    assert ramp.contactnet_input.total == 2048 and ramp.contactnet_output.total == 6


def test_default_starke_layouts_widen_only_the_local_phases():
    assert DEFAULT_PHASE_METHOD == "starke"
    starke, ramp = couch_layouts(), couch_layouts("ramp")
    assert starke.phases == "starke"
    c = starke.posenet_input.block("C")
    assert c.size == 2 * 13 * 3 + 13 * 2 * 2 == 130
    assert starke.posenet_input.size("C.hand_points") == 78 and starke.posenet_input.size("C.local_phases") == 52
    assert ramp.posenet_input.size("C.local_phases") == 26
    assert starke.posenet_input.total == 4684
    assert starke.gating_input.total == 130 + 312
    assert starke.controlnet_input.total == 66 + 42 + 28
    assert starke.controlnet_output.total == 42 + 28
    # everything that is not a local phase is laid out identically
    assert starke.posenet_output.fingerprint() == ramp.posenet_output.fingerprint()
    for name in ("J", "T", "G", "E", "I"):
        assert starke.posenet_input.slice(name) == ramp.posenet_input.slice(name)


def test_phase_blocks_are_as_wide_as_the_phases_module_makes_them(layouts):
    contact = np.zeros((40, 2), bool)
    contact[10:30, 0] = True
    phases = local_phases(contact, 30.0, method=layouts.phases, **({"first_sitting_frame": 0}
                                                                  if layouts.phases == "ramp" else {}))
    per_hand = 1 if phases.ndim == 2 else phases.shape[-1]
    for layout, path, keys in ((layouts.posenet_input, "C.local_phases", KEY_COUNT),
                               (layouts.controlnet_input, "local_phases", len(FUTURE_KEYS)),
                               (layouts.controlnet_output, "phase_updates", len(FUTURE_KEYS))):
        block = layout.block(path)
        assert block.count == keys and block.width == 2 * per_hand  # (right, left) per key
        assert layout.size(f"{path}.right") == per_hand


def test_blocks_are_contiguous_and_every_value_belongs_to_one_leaf(layouts):
    for name, layout in layouts.all.items():
        end = 0
        for block in layout.blocks:
            assert layout.offset(block.name) == end, (name, block.name)
            end += block.size
        assert end == layout.total
        # every leaf's indices, over all of its occurrences, partition the vector
        leaves = [path for path, *_ in layout.rows() if layout.block(path).parts is None]
        covered = np.concatenate([layout.indices(p) for p in leaves])
        assert np.array_equal(np.sort(covered), np.arange(layout.total)), name
        # each block's parts tile one occurrence exactly
        for path, _, size, _ in layout.rows():
            block = layout.block(path)
            assert block.size == size == block.count * block.width
            if block.parts is not None:
                assert block.parts.total == block.width


def test_lookups_by_name():
    pose = couch_layouts("ramp").posenet_input
    assert pose.offset("J") == 0 and pose.offset("T") == 264 and pose.offset("G") == 355
    assert pose.offset("E") == 472 and pose.offset("I") == 2506 and pose.offset("C") == 4554
    assert pose.slice("C") == slice(4554, 4658)
    assert pose.offset("C.hand_points.left") == 4554 + 39
    assert pose.offset("C.local_phases") == 4554 + 78
    assert pose.size("E.ring8") == 50
    # a part of a repeated block: every occurrence
    velocity = pose.indices("J.velocity")
    assert velocity.size == 66 and list(velocity[:6]) == [9, 10, 11, 21, 22, 23]
    np.testing.assert_array_equal(pose.indices("J.velocity").reshape(22, 3)[:, 0], 9 + 12 * np.arange(22))
    np.testing.assert_array_equal(pose.indices("C"), np.arange(4554, 4658))
    left_phases = pose.indices("C.local_phases.left")
    np.testing.assert_array_equal(left_phases, 4554 + 78 + 1 + 2 * np.arange(13))
    assert "C.local_phases.right" in pose and "C.nothing" not in pose and "J.position.x" not in pose
    with pytest.raises(UsageError, match="occurs 22 times"):
        pose.offset("J.position")
    with pytest.raises(UsageError, match="no block K"):
        pose.offset("K")
    with pytest.raises(UsageError, match="no parts"):
        pose.indices("J.position.x")
    with pytest.raises(UsageError, match="non-empty"):
        pose.block("")


def test_slicing_helpers_numpy_and_torch():
    layouts = couch_layouts()
    pose = layouts.posenet_input
    x = np.arange(3 * pose.total, dtype=np.float64).reshape(3, pose.total)
    parts = pose.split(x)
    assert list(parts) == list(pose.names)
    assert parts["T"].shape == (3, 91) and np.shares_memory(parts["T"], x)
    np.testing.assert_array_equal(pose.join(parts), x)
    np.testing.assert_array_equal(pose.take(x, "G"), x[:, 355:472])
    joints = pose.view(x, "J")
    assert joints.shape == (3, 22, 12)
    np.testing.assert_array_equal(joints[:, 5, 9:12], x[:, 5 * 12 + 9:5 * 12 + 12])
    velocity = pose.view(x, "J.velocity")  # a part of a repeated block: one row per joint
    np.testing.assert_array_equal(velocity, joints[:, :, 9:12])
    hands = pose.view(x, "C.hand_points.right")
    assert hands.shape == (3, 13, 3)
    phases = pose.view(x, "C.local_phases")
    assert phases.shape == (3, 13, 4)  # per key (right sin, right cos, left sin, left cos)
    np.testing.assert_array_equal(pose.view(x, "C.local_phases.left"), phases[:, :, 2:4])
    assert pose.view(x, "T.styles").shape == (3, 13, 3)
    torch = pytest.importorskip("torch")
    xt = torch.as_tensor(x)
    assert torch.equal(pose.take(xt, "J.velocity"), torch.as_tensor(x[:, pose.indices("J.velocity")]))
    assert tuple(pose.view(xt, "J").shape) == (3, 22, 12)
    # refused: the wrong width, a missing or unknown block, a block of the wrong size
    with pytest.raises(UsageError, match=r"\(\.\.\., 4684\)"):
        pose.take(x[:, :-1], "J")
    with pytest.raises(UsageError, match="missing"):
        pose.join({k: v for k, v in parts.items() if k != "E"})
    with pytest.raises(UsageError, match="unknown"):
        pose.join({**parts, "Z": parts["T"]})
    with pytest.raises(UsageError, match="block T needs"):
        pose.join({**parts, "T": parts["T"][:, :90]})
    with pytest.raises(UsageError, match="leading shape"):
        pose.join({**parts, "T": parts["T"][:2]})


def test_gating_and_output_blocks():
    ramp = couch_layouts("ramp")
    gating = ramp.gating_input
    assert gating.names == ("C", "phase_terms")
    assert gating.block("C") == ramp.posenet_input.block("C")  # C again, identically laid out
    assert gating.size("phase_terms") == 312 and gating.block("phase_terms").count == 13
    out = ramp.posenet_output
    assert out.names == ("posture", "future_joint_positions", "future_trajectory", "inverse_trajectory", "goals",
                         "contacts", "phase_updates")
    assert [out.size(n) for n in out.names] == [264, 66, 49, 28, 117, 5, 7]
    assert out.block("posture") == Block.repeat("posture", 22, ramp.posenet_input.block("J").parts,
                                                out.block("posture").doc)
    assert out.block("contacts").parts.names == CONTACT_LABELS
    control = ramp.controlnet_input
    assert [control.size(n) for n in control.names] == [66, 42, 14]
    assert control.block("hand_trajectories.right").count == 7


def test_encoder_inputs(layouts):
    slices = layouts.encoder_slices()
    sizes = {name: s.stop - s.start for name, s in slices.items()}
    c = 104 if layouts.phases == "ramp" else 130
    assert sizes == {"JT": 355, "G": 117, "E": 2034, "I": 2048, "C": c}
    assert slices["JT"].start == 0 and slices["C"].stop == layouts.posenet_input.total


def test_time_window_and_names():
    assert SERIES_SAMPLES == 61 and KEY_COUNT == 13 and CURRENT_KEY == 6
    assert KEY_SAMPLES == tuple(range(0, 61, 5))
    assert KEY_FRAME_OFFSETS == (-30, -25, -20, -15, -10, -5, 0, 5, 10, 15, 20, 25, 30)
    assert KEY_TIMES_S[0] == -1.0 and KEY_TIMES_S[CURRENT_KEY] == 0.0 and KEY_TIMES_S[-1] == 1.0
    assert np.allclose(np.diff(KEY_TIMES_S), 1 / 6)
    assert FUTURE_KEYS == (6, 7, 8, 9, 10, 11, 12)
    assert CONTROL_TRAJECTORY_SCALE[0] == 1.0 and CONTROL_TRAJECTORY_SCALE[-1] == 0.0
    assert len(BODY_JOINTS) == 22 and BODY_JOINTS == SMPL_JOINTS[:22]
    assert "left_hand" not in BODY_JOINTS and "right_wrist" in BODY_JOINTS
    assert CONTACT_LABELS == ("pelvis", "right_wrist", "left_wrist", "right_ankle", "left_ankle")
    assert set(CONTACT_LABELS) <= set(BODY_JOINTS)
    assert sum(ENV_RING_POINTS) == 226 and 9 * 226 == 2034


def test_version_and_fingerprints():
    for phases in PHASE_METHODS:
        layouts = couch_layouts(phases)
        # a layout change without a version bump and new fingerprints fails here
        assert FINGERPRINTS[layouts.version] == layouts.fingerprint(), layouts.version
        again = layouts_for(layouts.version, layouts.fingerprint())
        assert again.fingerprint() == layouts.fingerprint() and again.phases == phases
        assert set(layouts.all) == set(LAYOUT_NAMES)
    assert couch_layouts().version == "couch-layout-1-starke"
    assert couch_layouts("starke").fingerprint() != couch_layouts("ramp").fingerprint()
    with pytest.raises(UsageError, match="not one this code builds"):
        layouts_for("couch-layout-0-starke")
    with pytest.raises(UsageError, match="not one this code builds"):
        layouts_for("couch-layout-1-sawtooth")
    with pytest.raises(UsageError, match="without a version bump"):
        layouts_for("couch-layout-1-ramp", couch_layouts("starke").fingerprint())
    with pytest.raises(UsageError, match="phases must be one of"):
        couch_layouts("sinusoid")


def test_describe_lists_every_block():
    pose = couch_layouts().posenet_input
    text = pose.describe()
    assert text.splitlines()[0] == "PoseNet input (starke): 4684 values"
    assert "C.local_phases.left" in text and "x 22  J.velocity" in text
    assert len(text.splitlines()) == 1 + len(pose.rows())


def test_blocks_and_layouts_refuse_bad_definitions():
    xyz = Layout("xyz", (Block("x", 1), Block("y", 1), Block("z", 1)))
    assert Block.repeat("points", 4, xyz).size == 12 and Block.group("p", xyz).width == 3
    with pytest.raises(UsageError, match="do not split"):
        Block("b", 10, count=3)
    with pytest.raises(UsageError, match="parts hold 3"):
        Block("b", 8, parts=xyz, count=2)
    with pytest.raises(UsageError, match="without dots"):
        Block("a.b", 3)
    with pytest.raises(UsageError, match="positive integer"):
        Block("b", 0)
    with pytest.raises(UsageError, match="appears twice"):
        Layout("twice", (Block("a", 1), Block("a", 2)))
    with pytest.raises(UsageError, match="non-empty"):
        Layout("empty", ())
