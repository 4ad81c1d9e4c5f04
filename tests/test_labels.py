"""Contact labels, hand contact points and hand targets of an interaction (synth/labels.py)."""
from __future__ import annotations

import numpy as np
import pytest

from body.motion import Motion
from body.skeleton import JOINT_INDEX
from core.errors import InputError
from synth.chair import ChairMesh, box_mesh
from synth.labels import HAND_CONTACT_M, LABELS, interaction_labels

FPS = 30.0
SEAT_TOP = 0.45


def chair() -> ChairMesh:
    v, f = box_mesh([-0.25, -0.25, 0.40], [0.25, 0.25, SEAT_TOP])
    return ChairMesh(v, f, name="seat")


def scripted(frames: int, pelvis: np.ndarray, right_hand: np.ndarray, contacts: np.ndarray | None = None) -> Motion:
    """A Motion whose joints are all at the pelvis but the right hand: the labels read joints only."""
    joints = np.repeat(pelvis[:, None], 24, axis=1)
    joints[:, JOINT_INDEX["right_hand"]] = right_hand
    joints[:, JOINT_INDEX["left_hand"]] = pelvis + [0.0, 0.6, 0.0]  # far from the seat: never in contact
    return Motion(poses=np.zeros((frames, 72)), trans=pelvis.copy(), joints=joints, time=np.arange(frames) / FPS,
                  foot_contacts=contacts)


def test_a_hand_resting_on_the_seat_for_half_a_second_is_a_contact_with_its_own_target_and_a_brush_of_0_1_s_is_not():
    frames = 90
    pelvis = np.tile([1.5, 0.0, 0.95], (frames, 1))  # standing 1.5 m in front: never seated
    hand = np.tile([0.8, 0.0, 1.0], (frames, 1))
    hand[10:13] = [0.0, 0.1, SEAT_TOP + 0.02]  # 3 frames (0.1 s) at 2 cm: a brush
    hand[40:55] = [0.1, -0.1, SEAT_TOP + 0.03]  # 15 frames (0.5 s) at 3 cm: a contact
    out = interaction_labels(scripted(frames, pelvis, hand), chair())
    right = out.hand_contacts[:, 0]
    assert not right[10:13].any() and right[40:55].all() and right.sum() == 15
    np.testing.assert_allclose(out.hand_points[45, 0], [0.1, -0.1, SEAT_TOP], atol=1e-6)  # on the surface
    assert np.isnan(out.hand_points[20]).all()
    assert not out.labels[:, LABELS.index("pelvis")].any()
    # never seated: no target to go to next, but a hand in contact has its own point as target
    np.testing.assert_allclose(out.hand_targets[40:55, 0], np.tile([0.1, -0.1, SEAT_TOP], (15, 1)), atol=1e-6)
    assert np.isnan(out.hand_targets[:40]).all() and np.isnan(out.hand_targets[55:]).all()
    assert np.isnan(out.hand_targets[:, 1]).all()


def test_the_pelvis_over_the_seat_is_seated_and_hand_targets_start_at_the_first_seated_frame():
    frames = 120
    pelvis = np.tile([1.0, 0.0, 0.95], (frames, 1))
    pelvis[30:] = [0.0, 0.0, SEAT_TOP + 0.09]  # sits down at frame 30 (pelvis joint 9 cm above the seat)
    hand = np.tile([0.0, -0.6, 0.7], (frames, 1))
    hand[70:100] = [0.2, -0.2, SEAT_TOP + 0.01]  # then puts the right hand on the seat's front corner
    out = interaction_labels(scripted(frames, pelvis, hand), chair())
    seated = out.labels[:, 0]
    assert not seated[:30].any() and seated[30:].all()
    np.testing.assert_allclose(out.hand_targets[30:100, 0], np.tile([0.2, -0.2, SEAT_TOP], (70, 1)), atol=1e-6)
    assert np.isnan(out.hand_targets[:30, 0]).all() and np.isnan(out.hand_targets[100:, 0]).all()
    assert np.isnan(out.hand_targets[:, 1]).all()  # the left hand never touches


def test_ankle_labels_come_from_the_motions_own_foot_contacts_when_it_carries_them():
    frames = 40
    pelvis = np.tile([1.0, 0.0, 0.95], (frames, 1))
    feet = np.zeros((frames, 4), bool)
    feet[:20, 0] = True  # left heel
    feet[10:, 3] = True  # right toe
    out = interaction_labels(scripted(frames, pelvis, pelvis + [0.0, 0.0, 0.3], feet), chair())
    assert out.labels[:, LABELS.index("left_ankle")].tolist() == [True] * 20 + [False] * 20
    assert out.labels[:, LABELS.index("right_ankle")].tolist() == [False] * 10 + [True] * 30


def test_labels_refuse_a_single_frame_and_keep_the_published_order():
    assert LABELS == ("pelvis", "right_wrist", "left_wrist", "right_ankle", "left_ankle")
    assert HAND_CONTACT_M == 0.05
    one = np.array([[1.0, 0.0, 0.95]])
    with pytest.raises(InputError, match="two frames"):
        interaction_labels(scripted(1, one, one), chair())
