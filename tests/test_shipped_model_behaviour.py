"""What the shipped COUCH model (data/models/couch-default.safetensors) does on chairs it never saw.

The procedural chairs here are sim.chairs.random_chair_parameters draws: seeds 1001-1004 (chairs
and stools without armrests) and 1013, 1017 (armchairs) of the usual draw, and seeds 5001-5003 of
the armchair-only draw (``kinds=("armchair",)``). None is in the model's training data: its chairs
come from `dataset make --seed 21`, `--seed 22` and `--seed 31 --chairs armchair`, whose chair
parameters are other draws of continuous distributions. Each attempt is what `cli.py synth` does:
the standing start 2 m in front of the chair, the networks at 30 fps and the post-processing IK.
These tests hold the shipped weights to the issue's behaviour, so a retrained model that loses it
fails here. The seeds 1001-1017 were fixed before the model they are measured on was chosen; the
armchairs 1013 and 1017 were strict expected failures of the model before (it stood in front of the
seat) until the armchair fine-tune (README, "The shipped model") made them pass.
"""
from __future__ import annotations

import numpy as np
import pytest

import jobs.model
from sim.chairs import chair_mesh, contact_regions, random_chair_parameters
from synth.chair import ChairMesh
from synth.checkpoint import load_checkpoint
from synth.features import HAND_JOINTS
from synth.ik import post_process_ik
from synth.synthesis import FREE, ContactGoal, SynthesisRequest, scene_targets, synthesize

REACH_M = 0.10  # the issue: given contacts reached within 10 cm
UNSEEN_CHAIRS = (1001, 1002, 1003, 1004, 1013, 1017)
UNSEEN_ARMCHAIRS = (5001, 5002, 5003)  # drawn from the armchairs only


@pytest.fixture(scope="module")
def shipped():
    return load_checkpoint(jobs.model.SHIPPED_MODEL).networks


def _chair(seed: int, kinds=("stool", "chair", "armchair")):
    params = random_chair_parameters(seed, kinds=kinds)
    return params, ChairMesh(*chair_mesh(params), name=f"random {'/'.join(kinds)} {seed}")


def _middle(points: np.ndarray) -> np.ndarray:
    return points[len(points) // 2]


def _side_contacts(params) -> tuple[np.ndarray, np.ndarray]:
    """(right, left) chair frame: the armrest tops' middles, or the seat's side edges' without armrests."""
    regions = contact_regions(params)
    side = "armrest_{}_top" if params.armrests else "seat_{}_edge"
    return _middle(regions[side.format("right")]), _middle(regions[side.format("left")])


def _closest_after_activation(result, chair: ChairMesh) -> float:
    """The least, over the frames from the goal's activation on, of the farthest hand's distance to
    its target (every hand with a target at once), metres; inf where the goal never became active."""
    goal = result.report.goals[0]
    if goal.active_frame is None:
        return float("inf")
    targets = scene_targets(chair, goal.targets)
    has = np.all(np.isfinite(targets), axis=-1)
    hands = result.motion.joints[goal.active_frame:, list(HAND_JOINTS)]
    return float(np.linalg.norm(hands - targets[None], axis=-1)[:, has].max(axis=1).min())


@pytest.mark.parametrize("seed,kinds", [(seed, ("stool", "chair", "armchair")) for seed in UNSEEN_CHAIRS]
                         + [(seed, ("armchair",)) for seed in UNSEEN_ARMCHAIRS])
def test_the_shipped_model_sits_and_reaches_both_given_contacts_within_10_cm_on_an_unseen_chair(shipped, seed,
                                                                                                kinds):
    params, chair = _chair(seed, kinds)
    request = SynthesisRequest(chair, (ContactGoal(*_side_contacts(params)),), seconds=15.0, seed=0)
    result = synthesize(shipped, request, post_process=post_process_ik)
    assert result.report.goals[0].active_frame is not None, "the character never sat down"
    closest = _closest_after_activation(result, chair)
    assert closest <= REACH_M, f"both hands came no closer than {100 * closest:.1f} cm"


@pytest.mark.parametrize("seed", (1001, 1002, 1017))
def test_the_shipped_model_reaches_a_series_of_three_contacts_in_order(shipped, seed):
    params, chair = _chair(seed)
    right, left = _side_contacts(params)
    front = contact_regions(params)["seat_front_edge"]
    on_front = tuple(front[np.argmin(np.abs(front[:, 1] - y))] for y in (-0.15, 0.15))
    goals = (ContactGoal(right, FREE), ContactGoal(FREE, left), ContactGoal(*on_front))
    result = synthesize(shipped, SynthesisRequest(chair, goals, seconds=20.0, seed=0), post_process=post_process_ik)
    reached = [g.reached_frame for g in result.report.goals]
    assert None not in reached, f"goals reached at frames {reached}"
    assert reached == sorted(reached) and len(set(reached)) == 3, reached
    # each goal became active only once the one before was reached
    active = [g.active_frame for g in result.report.goals]
    assert all(active[i + 1] > reached[i] for i in range(2)), (active, reached)
