"""sim.interactions: the six interaction types of COUCH's table 1, checked with the project's own
measures (fusion.metrics.foot_skating_cm, synth.contact.capsule_penetration, synth.labels)."""
from __future__ import annotations

import numpy as np
import pytest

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
from synth.contact import CAPSULES, capsule_penetration
from synth.labels import interaction_labels

SEEDS = range(6)
TRUNK_AND_LEGS = [i for i, (a, b, _) in enumerate(CAPSULES)
                  if not any(k in a for k in ("collar", "shoulder", "elbow", "wrist"))]
HAND_JOINTS = [JOINT_INDEX["right_hand"], JOINT_INDEX["left_hand"]]


@pytest.fixture(scope="module")
def generated():
    return {(k, s): generate_interaction(k, s) for k in INTERACTION_TYPES for s in SEEDS}


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_project_checks(generated, kind):
    for seed in SEEDS:
        it = generated[kind, seed]
        m = it.motion
        assert m.mocap_framerate == 30.0 and np.allclose(np.diff(m.time), 1 / 30)
        assert m.contact_source == "simulation truth" and m.foot_contacts.any(axis=1).all()
        assert foot_skating_cm(m.joints, m.foot_contacts) <= 1.0
        pen = capsule_penetration(ChairMesh(*chair_mesh(it.chair)), m.joints)
        assert pen.per_capsule_m[:, TRUNK_AND_LEGS].max() <= 0.02, (kind, seed)
        err = np.linalg.norm(m.joints[:, HAND_JOINTS] - it.hand_targets, axis=-1)
        assert np.all(err[it.hand_contacts] <= 0.02), (kind, seed)
        assert np.isnan(it.hand_targets[~it.hand_contacts]).all()
        assert np.isfinite(it.hand_targets[it.hand_contacts]).all()
        fk = forward_kinematics(skeleton_from_height(1.75), m.poses, m.trans).positions
        assert np.abs(fk - m.joints).max() < 1e-9


@pytest.mark.parametrize("kind", INTERACTION_TYPES)
def test_contacts_by_type(generated, kind):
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
        labels = interaction_labels(it.motion, ChairMesh(*chair_mesh(it.chair)))
        seated = labels.labels[:, 0]
        assert seated.any() == (kind != "locomotion"), (kind, seed)
        # the project's own labeller finds the hands in contact wherever the generator says so
        assert np.all(labels.hand_contacts[it.hand_contacts]), (kind, seed)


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
