"""sim.interactions: the six interaction types of COUCH's table 1, checked with the project's own
measures (fusion.metrics.foot_skating_cm, synth.contact.capsule_penetration, synth.labels)."""
from __future__ import annotations

import numpy as np
import pytest

from body.capsules import CAPSULES
from body.skeleton import JOINT_INDEX, forward_kinematics, skeleton_from_height
from core.errors import UsageError
from fusion.metrics import foot_skating_cm
from sim.chairs import chair_mesh
from sim.interactions import (
    INTERACTION_SHARES,
    INTERACTION_TYPES,
    generate_interaction,
    generate_interactions,
    interaction_counts,
)
from synth.chair import ChairMesh
from synth.contact import capsule_penetration
from synth.labels import interaction_labels

SEEDS = range(6)
HAND_JOINTS = [JOINT_INDEX["right_hand"], JOINT_INDEX["left_hand"]]
THIGHS = [(JOINT_INDEX["right_hip"], JOINT_INDEX["right_knee"]), (JOINT_INDEX["left_hip"], JOINT_INDEX["left_knee"])]


@pytest.fixture(scope="module")
def generated():
    return {(k, s): generate_interaction(k, s) for k in INTERACTION_TYPES for s in SEEDS}


@pytest.fixture(scope="module")
def labelled(generated):
    return {key: interaction_labels(it.motion, ChairMesh(*chair_mesh(it.chair))) for key, it in generated.items()}


def _after(flags: np.ndarray, frames: int) -> np.ndarray:
    """flags, and the ``frames`` frames after each flagged one."""
    return np.convolve(flags, np.ones(frames + 1), mode="full")[: len(flags)] > 0


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_project_checks(generated, kind):
    for seed in SEEDS:
        it = generated[kind, seed]
        m = it.motion
        assert m.mocap_framerate == 30.0 and np.allclose(np.diff(m.time), 1 / 30)
        assert m.contact_source == "simulation truth" and m.foot_contacts.any(axis=1).all()
        assert foot_skating_cm(m.joints, m.foot_contacts) <= 1.0
        err = np.linalg.norm(m.joints[:, HAND_JOINTS] - it.hand_targets, axis=-1)
        assert np.all(err[it.hand_contacts] <= 0.02), (kind, seed)
        fk = forward_kinematics(skeleton_from_height(1.75), m.poses, m.trans).positions
        assert np.abs(fk - m.joints).max() < 1e-9


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_no_capsule_of_the_whole_body_goes_deeper_than_2_cm_into_the_chair(generated, kind):
    for seed in SEEDS:
        it = generated[kind, seed]
        pen = capsule_penetration(ChairMesh(*chair_mesh(it.chair)), it.motion.joints).per_capsule_m
        assert pen.shape[1] == len(CAPSULES)
        worst = int(np.argmax(pen.max(axis=0)))
        assert pen.max() <= 0.02, (kind, seed, CAPSULES[worst][:2], float(pen.max()))


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_hand_targets_hold_the_coming_contact_from_the_start_of_the_reach_and_are_nan_after_it(generated, kind):
    for seed in SEEDS:
        it = generated[kind, seed]
        for k in range(2):
            contact, target = it.hand_contacts[:, k], it.hand_targets[:, k]
            finite = np.isfinite(target).all(axis=1)
            assert np.array_equal(finite, np.isfinite(target).any(axis=1))  # a point or NaN, never partly
            assert finite[contact].all(), (kind, seed, k)
            spans, holds = _runs(finite), _runs(contact)
            assert len(spans) == len(holds), (kind, seed, k)  # each reach ends in exactly one contact
            for (a, b), (c, d) in zip(spans, holds):
                # the target span is the reach (no contact yet, at least half a second) then the contact, and
                # ends with it: the frame after the contact has no target
                assert a <= c and d == b and c - a >= 15, (kind, seed, k, a, b, c, d)
                assert not contact[a:c].any()
                np.testing.assert_array_equal(target[a:b], np.broadcast_to(target[c], (b - a, 3)))
                # the target during the reach is where the hand is going: far at the start, reached at the contact
                hand = it.motion.joints[a:b, HAND_JOINTS[k]]
                gap = np.linalg.norm(hand - target[c], axis=-1)
                assert gap[0] > 0.05 and gap[c - a] <= 0.02 and gap[0] > gap[(c - a) // 2] > gap[c - a], (kind, seed, k)
        if kind in ("no_contact", "locomotion"):
            assert np.isnan(it.hand_targets).all()


@pytest.mark.parametrize("kind", ["no_contact", "right_hand", "free_interaction"])
def test_seated_hands_rest_on_top_of_the_thighs_when_not_touching(generated, kind):
    for seed in SEEDS:
        it = generated[kind, seed]
        j = it.motion.joints
        seated = j[:, 0, 2] <= j[:, 0, 2].min() + 0.01
        for k, (hip, knee) in enumerate(THIGHS):
            # away from the touches: no target now and none in the second before (the hand lets go over < 1 s)
            m = seated & ~_after(np.isfinite(it.hand_targets[:, k, 0]), 30)
            assert m.sum() >= 15, (kind, seed, k)
            a, b, h = j[m, hip], j[m, knee], j[m, HAND_JOINTS[k]]
            s = np.clip(np.sum((h - a) * (b - a), -1) / np.sum((b - a) ** 2, -1), 0, 1)
            on = a + s[:, None] * (b - a)
            assert np.all((s > 0.3) & (s < 0.8)), (kind, seed, k)  # along the thigh, between hip and knee
            assert np.all(h[:, 2] - on[:, 2] >= 0.05), (kind, seed, k)  # above the femur: on the thigh's top
            assert np.all(np.linalg.norm(h - on, axis=-1) <= 0.11), (kind, seed, k)
            assert np.all(h[:, 2] >= it.chair.seat_height_m + 0.10), (kind, seed, k)


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_contacts_by_type(generated, labelled, kind):
    right = {"right_hand": True, "left_hand": False, "no_contact": False, "locomotion": False}
    left = {"right_hand": False, "left_hand": True, "no_contact": False, "locomotion": False}
    for seed in SEEDS:
        it = generated[kind, seed]
        r, l = it.hand_contacts[:, 0].any(), it.hand_contacts[:, 1].any()
        if kind in right:
            assert (r, l) == (right[kind], left[kind]), (kind, seed)
        elif kind == "both_hands":
            assert (it.hand_contacts[:, 0] & it.hand_contacts[:, 1]).any()
        else:  # free: at least one touch
            assert r or l
        labels = labelled[kind, seed]
        seated = labels.labels[:, 0]
        assert seated.any() == (kind != "locomotion"), (kind, seed)
        # the project's own labeller finds the hands in contact wherever the generator says so
        assert np.all(labels.hand_contacts[it.hand_contacts]), (kind, seed)


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_the_labeller_finds_no_hand_contact_away_from_the_generators_touches(generated, labelled, kind):
    # resting on the thighs, sitting down or standing up, a hand stays beyond the labeller's 5 cm of the chair:
    # it finds contacts only from a reach through the second after its let-go
    for seed in SEEDS:
        it, labels = generated[kind, seed], labelled[kind, seed]
        for k in range(2):
            near = _after(np.isfinite(it.hand_targets[:, k, 0]), 30)
            assert not (labels.hand_contacts[:, k] & ~near).any(), (kind, seed, k)


def test_sides_are_the_smpl_sides(generated):
    it = generated["right_hand", 0]
    assert np.all(it.hand_targets[it.hand_contacts[:, 0], 0, 1] < 0)  # the sitter's right is -y
    it = generated["left_hand", 0]
    assert np.all(it.hand_targets[it.hand_contacts[:, 1], 1, 1] > 0)


def test_reproducible():
    a, b = generate_interaction("free_interaction", 7), generate_interaction("free_interaction", 7)
    assert np.array_equal(a.motion.poses, b.motion.poses) and a.chair == b.chair
    assert np.array_equal(a.hand_targets, b.hand_targets, equal_nan=True)
    assert not np.array_equal(generate_interaction("free_interaction", 8).motion.trans[:1], a.motion.trans[:1])


def test_counts_follow_table_1():
    assert sum(interaction_counts(500).values()) == 500
    for k, c in interaction_counts(1000).items():
        assert abs(c / 1000 - INTERACTION_SHARES[k] / 100) < 0.002
    for n in (6, 7, 13):
        counts = interaction_counts(n)
        assert sum(counts.values()) == n and min(counts.values()) >= 1
    assert interaction_counts(3) == {"right_hand": 1, "left_hand": 0, "both_hands": 1, "no_contact": 1,
                                     "free_interaction": 0, "locomotion": 0}


def test_generate_interactions():
    items = generate_interactions(7, seed=2)
    assert sorted({i.kind for i in items}) == sorted(INTERACTION_TYPES)
    again = generate_interactions(7, seed=2)
    assert [i.seed for i in items] == [i.seed for i in again]


def test_errors():
    with pytest.raises(UsageError, match="interaction type"):
        generate_interaction("dance", 0)
    with pytest.raises(UsageError, match="non-negative integer"):
        interaction_counts(-1)
