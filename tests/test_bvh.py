"""BVH reading, writing, FK and unit / up-axis changes (body/rig.py, ingest/bvh.py).

Expected positions are worked out by hand from the BVH rule R = product of the rotation channels
in file order (column vectors): Rx(90) maps y -> z, Ry(90) maps z -> x, Rz(90) maps x -> y.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from body.rig import Bvh, BvhJoint, convert_up_axis, scale_bvh
from core.conventions import FRAME_TO_WORLD, MVN_SEGMENTS
from core.errors import InputError, UsageError
from core.rotations import (
    quat_angle_between,
    quat_change_basis,
    quat_from_euler,
    quat_to_matrix,
)
from ingest.bvh import format_bvh, parse_bvh, read_bvh, write_bvh

REAL_BVH = "xsens_upperbody_take.bvh"


def chain(root_channels: str, child_channels: str, frame: str, *, child_offset="0 10 0",
          end="0 5 0", frames=1, frame_time="0.0333333") -> str:
    """A hand-written two-joint BVH: ROOT A at the origin, JOINT B at child_offset, an End Site."""
    rc, cc = root_channels.split(), child_channels.split()
    return (
        "HIERARCHY\n"
        "ROOT A\n{\n"
        "  OFFSET 0 0 0\n"
        f"  CHANNELS {len(rc)} {' '.join(rc)}\n"
        "  JOINT B\n  {\n"
        f"    OFFSET {child_offset}\n"
        f"    CHANNELS {len(cc)} {' '.join(cc)}\n"
        f"    End Site\n    {{\n      OFFSET {end}\n    }}\n"
        "  }\n}\n"
        "MOTION\n"
        f"Frames: {frames}\n"
        f"Frame Time: {frame_time}\n"
        + "".join(frame + "\n" for _ in range(frames))
    )


POS6 = "Xposition Yposition Zposition"


# ---- FK against hand-computed positions ---------------------------------------------------------
@pytest.mark.parametrize(
    ("order", "angles", "offset", "expected_child"),
    [
        # R = Rz(90) Rx(90): Rx takes (0,10,0) to (0,0,10), Rz leaves it; the reverse gives (-10,0,0).
        ("Zrotation Xrotation Yrotation", "90 90 0", "0 10 0", (1.0, 2.0, 13.0)),
        # R = Rx(90) Ry(90): Ry takes (0,0,10) to (10,0,0), Rx leaves it; the reverse gives (0,-10,0).
        ("Xrotation Yrotation Zrotation", "90 90 0", "0 0 10", (11.0, 2.0, 3.0)),
        # R = Ry(90) Rx(90): Rx takes (0,10,0) to (0,0,10), Ry to (10,0,0); the reverse gives (0,0,10).
        ("Yrotation Xrotation Zrotation", "90 90 0", "0 10 0", (11.0, 2.0, 3.0)),
        # R = Rz(90) Ry(90) Rx(0): Ry takes (0,0,10) to (10,0,0), Rz to (0,10,0).
        ("Zrotation Yrotation Xrotation", "90 90 0", "0 0 10", (1.0, 12.0, 3.0)),
        # A single Z rotation of 90 deg takes (0,10,0) to (-10,0,0).
        ("Zrotation Xrotation Yrotation", "90 0 0", "0 10 0", (-9.0, 2.0, 3.0)),
    ],
)
def test_rotation_channels_compose_in_file_order_as_intrinsic_rotations(order, angles, offset, expected_child):
    text = chain(f"{POS6} {order}", "Zrotation Xrotation Yrotation", f"1 2 3 {angles} 0 0 0", child_offset=offset)
    pose = parse_bvh(text).global_transforms()
    np.testing.assert_allclose(pose.positions[0, 0], [1, 2, 3], atol=1e-9)
    np.testing.assert_allclose(pose.positions[0, 1], expected_child, atol=1e-9)


def test_end_site_follows_the_child_joint_rotation():
    # Root Rz(90), child Rx(90): End Site (0,5,0) -> Rx -> (0,0,5) -> Rz -> (0,0,5); child at (-10,0,0).
    text = chain(f"{POS6} Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation", "0 0 0 90 0 0 0 90 0")
    pose = parse_bvh(text).global_transforms()
    np.testing.assert_allclose(pose.positions[0, 1], [-10, 0, 0], atol=1e-9)
    np.testing.assert_allclose(pose.end_sites[1][0], [-10, 0, 5], atol=1e-9)
    assert set(pose.end_sites) == {1}


def test_local_quaternions_match_the_euler_product_in_file_order():
    text = chain(f"{POS6} Yrotation Xrotation Zrotation", "Xrotation Zrotation Yrotation", "0 0 0 10 20 30 40 50 60")
    q = parse_bvh(text).local_quaternions()
    ry, rx, rz = (quat_to_matrix(quat_from_euler(a, np.deg2rad([v, 0, 0]))) for a, v in
                  (("yxz", 10), ("xyz", 20), ("zxy", 30)))
    np.testing.assert_allclose(quat_to_matrix(q[0, 0]), ry @ rx @ rz, atol=1e-12)
    rx2, rz2, ry2 = (quat_to_matrix(quat_from_euler(a, np.deg2rad([v, 0, 0]))) for a, v in
                     (("xyz", 40), ("zxy", 50), ("yxz", 60)))
    np.testing.assert_allclose(quat_to_matrix(q[0, 1]), rx2 @ rz2 @ ry2, atol=1e-12)


def test_rotation_only_root_sits_at_its_offset():
    text = chain("Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation", "90 0 0 0 0 0")
    text = text.replace("OFFSET 0 0 0", "OFFSET 5 6 7", 1)
    b = parse_bvh(text)
    assert b.joints[0].channels == ("Zrotation", "Xrotation", "Yrotation")
    pose = b.global_transforms()
    np.testing.assert_allclose(pose.positions[0, 0], [5, 6, 7])
    np.testing.assert_allclose(pose.positions[0, 1], [-5, 6, 7], atol=1e-9)


def test_position_channels_on_a_child_add_to_its_offset_in_any_subset():
    text = chain("Zrotation Xrotation Yrotation", "Yposition Zrotation", "0 0 0 4 0")
    b = parse_bvh(text)
    assert b.motion.shape == (1, 5)
    np.testing.assert_allclose(b.positions()[0, 1], [0, 14, 0])
    np.testing.assert_allclose(b.global_transforms().end_sites[1][0], [0, 19, 0])


def test_partial_rotation_channels_compose_what_is_there():
    text = chain(f"{POS6} Zrotation", "Xrotation", "0 0 0 90 90")
    pose = parse_bvh(text).global_transforms()
    np.testing.assert_allclose(pose.positions[0, 1], [-10, 0, 0], atol=1e-9)
    # End Site (0,5,0): Rx(90) -> (0,0,5); Rz(90) keeps z.
    np.testing.assert_allclose(pose.end_sites[1][0], [-10, 0, 5], atol=1e-9)


# ---- layout variations ---------------------------------------------------------------------------
def test_crlf_tabs_blank_lines_and_braces_on_keyword_lines_read_the_same():
    plain = chain(f"{POS6} Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation",
                  "1 2 3 10 20 30 40 50 60", frames=2)
    messy = (plain.replace("ROOT A\n{", "ROOT A {").replace("  ", "\t").replace(" 2 3 ", "\t2\t 3 ")
             .replace("\n", "\r\n").replace("MOTION", "\r\nMOTION").replace("Frames:", "\r\n\r\nFrames:"))
    messy += "\r\n\r\n"
    a, b = parse_bvh(plain), parse_bvh(messy)
    assert a.names == b.names and [j.channels for j in a.joints] == [j.channels for j in b.joints]
    np.testing.assert_array_equal(a.motion, b.motion)
    np.testing.assert_array_equal(a.offsets, b.offsets)


@pytest.mark.parametrize("written, seconds", [("0.0333333", 0.0333333), ("3.333333e-02", 0.03333333),
                                              (".008333", 0.008333), ("1E-2", 0.01), ("0.016667", 0.016667)])
def test_frame_time_reads_in_any_float_format(written, seconds):
    b = parse_bvh(chain(POS6, "Zrotation", "0 0 0 0", frame_time=written))
    assert b.frame_time_s == pytest.approx(seconds, rel=1e-12)


def test_utf8_byte_order_mark_is_skipped(tmp_path):
    path = tmp_path / "bom.bvh"
    path.write_bytes(b"\xef\xbb\xbf" + chain(POS6, "Zrotation", "1 2 3 4").encode())
    np.testing.assert_array_equal(read_bvh(path).motion, [[1, 2, 3, 4]])


def test_zero_frames_reads_as_an_empty_motion():
    b = parse_bvh(chain(POS6, "Zrotation", "", frames=0).replace("Frames: 0\n", "Frames: 0\n"))
    assert b.motion.shape == (0, 4)
    assert b.local_quaternions().shape == (0, 2, 4)


# ---- malformed files: InputError naming the file and the line ----------------------------------
GOOD = chain(f"{POS6} Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation",
             "1 2 3 10 20 30 40 50 60", frames=3)
# Line numbers of GOOD: 1 HIERARCHY, 2 ROOT A, 3 {, 4 OFFSET, 5 CHANNELS, 6 JOINT B, 7 {, 8 OFFSET,
# 9 CHANNELS, 10 End Site, 11 {, 12 OFFSET, 13 }, 14 }, 15 }, 16 MOTION, 17 Frames, 18 Frame Time,
# 19..21 frames.
MALFORMED = [
    ("missing_channels", GOOD.replace("    CHANNELS 3 Zrotation Xrotation Yrotation\n", ""), 9, "no CHANNELS"),
    ("channel_count_above_names", GOOD.replace("CHANNELS 3 Zrotation", "CHANNELS 4 Zrotation"), 10,
     "not a BVH channel"),
    ("unknown_channel", GOOD.replace("CHANNELS 3 Zrotation Xrotation", "CHANNELS 3 Zrotation Wrotation"), 9,
     "'Wrotation'"),
    ("duplicate_channel", GOOD.replace("CHANNELS 3 Zrotation Xrotation", "CHANNELS 3 Zrotation Zrotation"), 9,
     "twice"),
    ("short_offset", GOOD.replace("OFFSET 0 10 0", "OFFSET 0 10"), 9, "not a number"),
    ("nan_offset", GOOD.replace("OFFSET 0 10 0", "OFFSET 0 nan 0"), 8, "finite"),
    ("frame_too_short", GOOD[: GOOD.rindex("1 2 3")] + "1 2 3 10 20 30 40 50\n", 21, "8 values"),
    ("frame_too_long", GOOD.replace("1 2 3 10 20 30 40 50 60\n", "1 2 3 10 20 30 40 50 60 70\n", 1), 19,
     "10 values"),
    ("non_numeric_value", GOOD[: GOOD.rindex("1 2 3")] + "1 2 3 10 abc 30 40 50 60\n", 21, "'abc'"),
    ("comma_decimal", GOOD.replace("1 2 3 10 20", "1 2 3 10,5 20", 1), 19, "'10,5'"),
    ("nan_value", GOOD[: GOOD.rindex("1 2 3")] + "1 2 3 10 nan 30 40 50 60\n", 21, "non-finite"),
    ("inf_value", GOOD.replace("1 2 3 10 20", "1 2 3 10 -inf", 1), 19, "non-finite"),
    ("fewer_frames_than_declared", GOOD.replace("Frames: 3", "Frames: 4"), 21, "holds 3 frames"),
    ("more_frames_than_declared", GOOD.replace("Frames: 3", "Frames: 2"), 21, "holds 3 frames"),
    ("truncated_hierarchy", GOOD[: GOOD.index("    End Site")], 9, "ends inside joint 'B'"),
    ("unclosed_root_before_motion", GOOD.replace("  }\n}\nMOTION", "  }\nMOTION"), 15, "ends inside joint 'A'"),
    ("stray_closing_brace", GOOD.replace("  }\n}\nMOTION", "  }\n}\n}\nMOTION"), 16, "expected ROOT"),
    ("joint_outside_braces", GOOD.replace("ROOT A\n{\n", "ROOT A\n"), 3, "expected '{'"),
    ("end_without_site", GOOD.replace("End Site", "End Sight"), 10, "End Sight"),
    ("no_hierarchy_keyword", GOOD.replace("HIERARCHY\n", "\n"), 2, "starts with HIERARCHY"),
    ("no_motion_section", GOOD[: GOOD.index("MOTION")], 15, "without a MOTION"),
    ("bad_frames_count", GOOD.replace("Frames: 3", "Frames: three"), 17, "whole number"),
    ("missing_frame_time", GOOD.replace("Frame Time: 0.0333333", "Time: 0.0333333"), 18, "Frame Time"),
    ("zero_frame_time", GOOD.replace("Frame Time: 0.0333333", "Frame Time: 0"), 18, "positive"),
    ("duplicate_joint_name", GOOD.replace("JOINT B", "JOINT A"), 6, "used twice"),
    ("no_root", "HIERARCHY\nMOTION\nFrames: 0\nFrame Time: 0.1\n", 2, "no ROOT"),
]


@pytest.mark.parametrize(("case", "text", "line", "fragment"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_file_raises_input_error_naming_file_and_line(tmp_path, case, text, line, fragment):
    path = tmp_path / f"{case}.bvh"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_bvh(path)
    message = str(info.value)
    assert message.startswith(f"{path}:{line}:"), message
    assert fragment in message, message


def test_empty_file_is_an_input_error(tmp_path):
    path = tmp_path / "empty.bvh"
    path.write_text("\n\n")
    with pytest.raises(InputError, match=rf"{path}:2: the file holds no BVH hierarchy"):
        read_bvh(path)


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(0, len(GOOD)), junk=st.text(alphabet="0123456789 .-+e{}\n\tnaifAB", max_size=8),
       drop=st.integers(0, 8))
def test_damaged_files_raise_only_input_errors_and_never_read_half(cut, junk, drop):
    text = GOOD[:cut] + junk + GOOD[cut + drop:]
    try:
        b = parse_bvh(text)
    except InputError as exc:
        assert str(exc).startswith("<bvh>:")
        return
    assert np.isfinite(b.motion).all() and np.isfinite(b.offsets).all()
    assert b.motion.shape[1] == sum(len(j.channels) for j in b.joints)


def test_non_utf8_bytes_name_the_line(tmp_path):
    path = tmp_path / "latin.bvh"
    path.write_bytes(GOOD.replace("JOINT B", "JOINT B\xe9").encode("latin-1"))
    with pytest.raises(InputError, match=rf"{path}:6: not UTF-8"):
        read_bvh(path)


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_bvh(tmp_path / "absent.bvh")


def test_the_good_base_of_the_malformed_cases_reads():
    b = parse_bvh(GOOD)
    assert b.frame_count == 3 and b.names == ["A", "B"]


# ---- writing and round trips --------------------------------------------------------------------
def test_written_file_has_the_standard_tab_indented_layout():
    b = parse_bvh(chain(f"{POS6} Zrotation Xrotation Yrotation", "Zrotation Xrotation Yrotation",
                        "1 2 3 10 20 30 40 50 60", frame_time="0.5"))
    assert format_bvh(b, precision=2) == (
        "HIERARCHY\nROOT A\n{\n\tOFFSET 0.00 0.00 0.00\n"
        "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        "\tJOINT B\n\t{\n\t\tOFFSET 0.00 10.00 0.00\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n"
        "\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0.00 5.00 0.00\n\t\t}\n\t}\n}\n"
        "MOTION\nFrames: 1\nFrame Time: 0.5\n"
        "1.00 2.00 3.00 10.00 20.00 30.00 40.00 50.00 60.00\n"
    )


def _random_bvh(rng: np.random.Generator, frames: int, joints: int, orders=("ZXY", "YXZ", "XYZ")) -> Bvh:
    js = []
    for i in range(joints):
        order = orders[i % len(orders)]
        ch = (("Xposition", "Yposition", "Zposition") if i == 0 else ()) + tuple(f"{a}rotation" for a in order)
        js.append(BvhJoint(name=f"j{i}", parent=i - 1 if i else -1, offset=rng.uniform(-20, 20, 3), channels=ch,
                           end_site=rng.uniform(-5, 5, 3) if i == joints - 1 else None))
    width = sum(len(j.channels) for j in js)
    return Bvh(joints=js, frame_time_s=1 / 120, motion=rng.uniform(-180, 180, (frames, width)))


def _assert_same(a: Bvh, b: Bvh, atol: float) -> None:
    assert a.names == b.names
    assert [j.parent for j in a.joints] == [j.parent for j in b.joints]
    assert [j.channels for j in a.joints] == [j.channels for j in b.joints]
    np.testing.assert_allclose(a.offsets, b.offsets, atol=atol)
    for ja, jb in zip(a.joints, b.joints):
        assert (ja.end_site is None) == (jb.end_site is None)
        if ja.end_site is not None:
            np.testing.assert_allclose(ja.end_site, jb.end_site, atol=atol)
    assert a.frame_time_s == b.frame_time_s
    np.testing.assert_allclose(a.motion, b.motion, atol=atol, rtol=0)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frames=st.integers(0, 12), joints=st.integers(1, 6))
def test_read_write_read_is_lossless_to_1e4_degrees(tmp_path_factory, seed, frames, joints):
    original = _random_bvh(np.random.default_rng(seed), frames, joints)
    path = tmp_path_factory.mktemp("rt") / "take.bvh"
    write_bvh(path, original)
    again = read_bvh(path)
    _assert_same(original, again, atol=1e-4)
    write_bvh(path, again)
    _assert_same(again, read_bvh(path), atol=1e-12)  # a second trip changes nothing at all


def test_quaternion_round_trip_through_euler_channels_is_exact_to_1e6():
    rng = np.random.default_rng(7)
    frames, joints = 200, 5
    q = rng.normal(size=(frames, joints, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    skeleton = _random_bvh(rng, 1, joints).joints
    root = rng.uniform(-100, 100, (frames, 3))
    for orders in ("ZXY", ["XYZ", "YXZ", "ZYX", "XZY", "YZX"]):
        b = Bvh.from_local_rotations(skeleton, 1 / 60, root, q, orders)
        assert quat_angle_between(b.local_quaternions(), q).max() < 1e-6
        np.testing.assert_allclose(b.positions()[:, 0], root, atol=1e-9)
        if isinstance(orders, list):
            assert b.joints[2].channels == ("Zrotation", "Yrotation", "Xrotation")


def test_euler_channels_are_unwrapped_across_180_degrees():
    # Two full turns about Z at 5 deg per frame: the channel climbs to 720 instead of jumping by 360.
    angles = np.deg2rad(np.arange(0, 725, 5.0))
    q = quat_from_euler("ZXY", np.stack([angles, np.full_like(angles, 0.2), np.full_like(angles, -0.3)], -1))
    joint = BvhJoint("r", -1, np.zeros(3), ())
    b = Bvh.from_local_rotations([joint], 1 / 30, np.zeros((len(angles), 3)), q[:, None], "ZXY")
    z = b.motion[:, 3]
    assert np.abs(np.diff(z)).max() < 5.0 + 1e-6
    assert z[-1] == pytest.approx(720.0, abs=1e-6)
    assert quat_angle_between(b.local_quaternions()[:, 0], q).max() < 1e-9


def test_from_local_rotations_refuses_inconsistent_shapes():
    joint = BvhJoint("r", -1, np.zeros(3), ())
    with pytest.raises(UsageError):
        Bvh.from_local_rotations([joint], 0.1, np.zeros((2, 3)), np.zeros((2, 2, 4)), "ZXY")
    with pytest.raises(UsageError):
        Bvh.from_local_rotations([joint], 0.1, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1, 1)), "ZZY")
    with pytest.raises(UsageError, match="non-zero"):
        Bvh.from_local_rotations([joint], 0.1, np.zeros((2, 3)), np.zeros((2, 1, 4)), "ZXY")


def test_joints_without_channels_round_trip_their_frame_count(tmp_path):
    b = Bvh([BvhJoint("r", -1, np.array([1.0, 2.0, 3.0]), ())], 0.1, np.zeros((4, 0)))
    write_bvh(tmp_path / "still.bvh", b)
    assert read_bvh(tmp_path / "still.bvh").motion.shape == (4, 0)


def test_writer_refuses_joint_names_a_reader_would_split():
    b = Bvh([BvhJoint("left hip", -1, np.zeros(3), ())], np.float64(0.1), np.zeros((1, 0)))
    with pytest.raises(UsageError, match="single tokens"):
        format_bvh(b)
    assert "Frame Time: 0.1\n" in format_bvh(replace(b, joints=[BvhJoint("hip", -1, np.zeros(3), ())]))


def test_bvh_refuses_motion_that_does_not_fit_the_channels():
    joint = BvhJoint("r", -1, np.zeros(3), ("Zrotation",))
    with pytest.raises(UsageError, match="declare 1 channels"):
        Bvh([joint], 0.1, np.zeros((3, 2)))


def test_write_is_atomic_and_leaves_no_partial_file(tmp_path):
    path = tmp_path / "take.bvh"
    path.write_text("old contents")
    b = parse_bvh(GOOD)
    with pytest.raises(UsageError):
        write_bvh(path, b, precision=-1)
    assert path.read_text() == "old contents"
    with pytest.raises(UsageError, match="missing"):  # a folder that is not there: the caller's error, named
        write_bvh(tmp_path / "missing" / "take.bvh", b)
    write_bvh(path, b)
    assert read_bvh(path).frame_count == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["take.bvh"]


# ---- units and up axis --------------------------------------------------------------------------
def test_scale_bvh_scales_lengths_and_keeps_rotations():
    b = parse_bvh(GOOD)
    m = scale_bvh(b, 0.01)
    pb, pm = b.global_transforms(), m.global_transforms()
    np.testing.assert_allclose(pm.positions, pb.positions * 0.01, atol=1e-12)
    np.testing.assert_allclose(pm.end_sites[1], pb.end_sites[1] * 0.01, atol=1e-12)
    np.testing.assert_allclose(pm.rotations, pb.rotations, atol=1e-12)
    with pytest.raises(UsageError):
        scale_bvh(b, 0)


def test_convert_up_axis_y_to_z_maps_positions_and_conjugates_rotations():
    text = chain(f"{POS6} Yrotation Xrotation Zrotation", "Xposition Zrotation Xrotation Yrotation",
                 "1 2 3 10 20 30 4 40 50 60", frames=1)
    b = parse_bvh(text)
    z = convert_up_axis(b, "y", "z")
    m = FRAME_TO_WORLD["YUP"]
    pb, pz = b.global_transforms(), z.global_transforms()
    np.testing.assert_allclose(pz.positions, np.einsum("ij,fkj->fki", m, pb.positions), atol=1e-9)
    np.testing.assert_allclose(pz.end_sites[1], pb.end_sites[1] @ m.T, atol=1e-9)
    expected = quat_change_basis(b.local_quaternions(), m)  # R' = M R M^T
    assert quat_angle_between(z.local_quaternions(), expected).max() < 1e-9
    # Y-up (x, y, z) is Z-up (y, z, x): Y -> Z, X -> Y, Z -> X, order kept, positions listed X Y Z.
    assert z.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert z.joints[1].channels == ("Yposition", "Xrotation", "Yrotation", "Zrotation")
    back = convert_up_axis(z, "z", "y")
    _assert_same(b, back, atol=1e-12)


def test_convert_up_axis_refuses_unknown_axes():
    with pytest.raises(UsageError):
        convert_up_axis(parse_bvh(GOOD), "y", "x")


# ---- the real MVN export ------------------------------------------------------------------------
MVN_BVH_NAMES = [
    "Hips", "Chest", "Chest2", "Chest3", "Chest4", "Neck", "Head",
    "RightCollar", "RightShoulder", "RightElbow", "RightWrist",
    "LeftCollar", "LeftShoulder", "LeftElbow", "LeftWrist",
    "RightHip", "RightKnee", "RightAnkle", "RightToe", "LeftHip", "LeftKnee", "LeftAnkle", "LeftToe",
]


def test_real_mvn_bvh_reads_with_its_hierarchy_channels_and_cm_offsets(real_data):
    b = read_bvh(real_data / REAL_BVH)
    # 112 frames: MVN's rest-pose frame, then MVNX normal frames 0..110 (shared/data/real/README.md).
    assert b.frame_count == 112 and b.motion.shape == (112, 6 + 22 * 3)
    assert b.frame_time_s == pytest.approx(1 / 60, abs=1e-6)
    assert b.names == MVN_BVH_NAMES
    assert b.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation")
    assert all(j.channels == ("Yrotation", "Xrotation", "Zrotation") for j in b.joints[1:])
    assert [j.parent for j in b.joints][:8] == [-1, 0, 1, 2, 3, 4, 5, 4]
    np.testing.assert_allclose(b.joints[1].offset, [0.0, 11.495990, -0.022047])  # cm, Y up
    np.testing.assert_allclose(b.joints[8].offset, [-13.824266, 0.0, 0.0])
    assert b.motion[0, 1] == pytest.approx(86.390162)  # rest-pose hip height, cm
    assert sorted(b.global_transforms().end_sites) == [6, 10, 14, 18, 22]


def test_real_mvn_bvh_write_read_gives_the_same_values(real_data, tmp_path):
    b = read_bvh(real_data / REAL_BVH)
    write_bvh(tmp_path / "again.bvh", b)
    _assert_same(b, read_bvh(tmp_path / "again.bvh"), atol=0.0)  # the file has 6 decimals, as written


def test_real_mvn_bvh_quaternions_survive_from_local_rotations(real_data):
    b = read_bvh(real_data / REAL_BVH)
    again = Bvh.from_local_rotations(b.joints, b.frame_time_s, b.positions()[:, 0], b.local_quaternions(), "YXZ")
    assert [j.channels for j in again.joints] == [j.channels for j in b.joints]
    np.testing.assert_allclose(again.motion, b.motion, atol=1e-6)


# MVN's BVH and MVNX exports of the same take agree to rounding once the frames are aligned as they
# really are: BVH frame 0 is the rest pose and BVH frame k is MVNX frame k for k >= 1 (measured;
# shared/data/real/README.md says k+1 <-> k, which leaves the 0.2-4.7 deg differences it lists).
ALIGNED_TOLERANCE_DEG = 0.01


def test_real_mvn_bvh_global_rotations_match_the_mvnx_segment_orientations(real_data):
    """Independent proof of the composition order: FK of the BVH equals MVNX's own orientations."""
    from ingest.mvnx import load_mvnx

    b = read_bvh(real_data / REAL_BVH)
    take = load_mvnx(real_data / "xsens_upperbody_take.mvnx")
    m = FRAME_TO_WORLD["YUP"]
    bvh_global = b.global_transforms().rotations[1:]
    mvnx = m.T @ quat_to_matrix(take.orientation[1: 1 + bvh_global.shape[0]]) @ m  # Z up -> the BVH's Y up
    rel = np.swapaxes(bvh_global, -1, -2) @ mvnx
    err = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))).max(axis=0)
    for k, segment in enumerate(MVN_SEGMENTS):
        assert err[k] < ALIGNED_TOLERANCE_DEG, (segment, err[k])


# ---- speed ---------------------------------------------------------------------------------------
def test_a_large_file_round_trips(tmp_path):
    """10,000 frames x 60 joints (183 channels); speed is benchmarks/formats.py's to measure."""
    big = _random_bvh(np.random.default_rng(1), 10_000, 60)
    path = tmp_path / "big.bvh"
    write_bvh(path, big)
    again = read_bvh(path)
    assert again.motion.shape == (10_000, 183)
    np.testing.assert_allclose(again.motion, big.motion, atol=1e-6)
    pose = again.global_transforms()
    assert pose.positions.shape == (10_000, 60, 3)
