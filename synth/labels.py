"""Contact labels of a human-chair interaction, per frame, from the motion and the chair.

The five labels PoseNet predicts, in this order (the published code's): pelvis on the seat, right
wrist at a contact, left wrist at a contact, right ankle on the floor, left ankle on the floor.
- A hand is in contact where its SMPL hand joint (right_hand, left_hand: the point that must reach a
  contact in synthesis) is within HAND_CONTACT_M (5 cm, the published code's) of the chair's surface
  for at least MIN_CONTACT_S (0.2 s) in a row; shorter touches are a hand passing by. The contact
  point of a run is the mean of the nearest surface points over the run (chair frame).
- The pelvis is on the seat where the pelvis joint is within SEAT_CONTACT_M of the chair's surface,
  above the chair's footprint, for MIN_CONTACT_S in a row: SMPL's pelvis joint sits 9-10 cm above
  the seat of a seated person, so 15 cm takes a sitter and leaves a person standing in front.
- An ankle is on the floor where that foot's heel or toe is in contact (body.contacts: height and
  speed with hysteresis; the Motion's own flags where it carries them).
Hand targets: per frame and hand, the point of the contact it is in, else of its next contact, from
the first frame the pelvis is on the seat on (the published code's rule: a target is what the hand
goes to next while seated; NaN where none). A contact before the first seated frame (a hand on an
armrest while sitting down) still has its own point as target on its frames: a hand in contact
always has a target (the dataset layout's rule, ingest.dataset_files).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from body.contacts import contact_points, detect_contacts
from body.skeleton import JOINT_INDEX
from core.conventions import FOOT_CONTACTS
from core.errors import InputError
from fusion.metrics import contact_runs
from synth.chair import ChairMesh

HAND_CONTACT_M = 0.05
SEAT_CONTACT_M = 0.15
MIN_CONTACT_S = 0.2
LABELS = ("pelvis", "right_wrist", "left_wrist", "right_ankle", "left_ankle")
HANDS = ("right_hand", "left_hand")  # the SMPL joints standing for the hands, in LABELS' order


@dataclass(frozen=True)
class InteractionLabels:
    """labels (T, 5) bool in LABELS order; hand_contacts (T, 2) the hands' contact flags (right, left);
    hand_points (T, 2, 3) chair frame, each hand's current contact point (NaN off contact);
    hand_targets (T, 2, 3) chair frame, the contact each hand is at or goes to next (NaN: none)."""

    labels: np.ndarray
    hand_contacts: np.ndarray
    hand_points: np.ndarray
    hand_targets: np.ndarray


def at_least(flags: np.ndarray, frames: int) -> np.ndarray:
    """``flags`` with the runs shorter than ``frames`` removed."""
    out = np.zeros(len(flags), bool)
    for a, b in contact_runs(flags):
        if b - a >= frames:
            out[a:b] = True
    return out


def interaction_labels(motion, chair: ChairMesh, *, hand_contact_m: float = HAND_CONTACT_M,
                       seat_contact_m: float = SEAT_CONTACT_M, min_contact_s: float = MIN_CONTACT_S) -> InteractionLabels:
    """The labels, contact points and hand targets of a Motion (scene frame) with ``chair`` (module docstring)."""
    t = motion.frame_count
    if t < 2:
        raise InputError("a motion of fewer than two frames has no contacts to label")
    rate = float(motion.mocap_framerate) or float(1.0 / np.median(np.diff(motion.time)))
    frames = max(1, int(round(min_contact_s * rate)))
    joints = chair.to_chair(motion.joints)  # (T, 24, 3) chair frame
    lo, hi = chair.bounds
    pelvis = joints[:, JOINT_INDEX["pelvis"]]
    over = np.all((pelvis[:, :2] >= lo[:2]) & (pelvis[:, :2] <= hi[:2]), axis=1)
    seated = at_least(over & (chair.distance(pelvis) <= seat_contact_m), frames)

    hands = joints[:, [JOINT_INDEX[h] for h in HANDS]]  # (T, 2, 3)
    near = chair.closest_points(hands)
    touching = np.linalg.norm(hands - near, axis=-1) <= hand_contact_m
    contacts = np.stack([at_least(touching[:, k], frames) for k in range(2)], axis=1)
    points = np.full((t, 2, 3), np.nan)
    targets = np.full((t, 2, 3), np.nan)
    first_seated = int(np.argmax(seated)) if seated.any() else t
    for k in range(2):
        hand_runs = contact_runs(contacts[:, k])
        for a, b in hand_runs:
            points[a:b, k] = near[a:b, k].mean(axis=0)
        # the target: the run the hand is in, else the next one; only from the first seated frame on
        nxt = 0
        for f in range(first_seated, t):
            while nxt < len(hand_runs) and hand_runs[nxt][1] <= f:
                nxt += 1
            if nxt < len(hand_runs):
                targets[f, k] = points[hand_runs[nxt][0], k]
        for a, b in hand_runs:
            targets[a:b, k] = points[a, k]

    if motion.contacts_known:
        feet = motion.foot_contacts
    else:
        feet = detect_contacts(contact_points(motion.joints), motion.time).contacts
    ankle = {side: feet[:, FOOT_CONTACTS.index(f"{side}_heel")] | feet[:, FOOT_CONTACTS.index(f"{side}_toe")]
             for side in ("right", "left")}
    labels = np.stack([seated, contacts[:, 0], contacts[:, 1], ankle["right"], ankle["left"]], axis=1)
    return InteractionLabels(labels, contacts, points, targets)
