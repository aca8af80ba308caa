"""The execution ranking: E / max E + (1 - cos of the wrist rotation angle), ascending."""

from __future__ import annotations

import math

import numpy as np
import pytest

from velvet.geometry import from_rotvec
from velvet.grasping.ranking import execution_order, rank_grasps, ranking_scores


def test_scores_are_normalised_energy_plus_rotation_term():
    energies = np.array([10.0, 5.0, 20.0])
    targets = np.stack([from_rotvec([0, 0, 0]), from_rotvec([0, 0, math.pi / 2]), from_rotvec([math.pi, 0, 0])])
    current = np.eye(4)
    scores = ranking_scores(energies, targets, current)
    np.testing.assert_allclose(scores, [0.5 + 0.0, 0.25 + 1.0, 1.0 + 2.0], atol=1e-12)
    np.testing.assert_array_equal(rank_grasps(energies, targets, current), [0, 1, 2])


def test_rotation_term_uses_the_relative_rotation_from_the_current_wrist():
    current = from_rotvec([0, 0.3, 0])
    target = from_rotvec([0, 0.3 + 0.5, 0])  # 0.5 rad further about the same axis
    score = ranking_scores(np.array([4.0]), target[None], current)
    assert score[0] == pytest.approx(1.0 + 1.0 - math.cos(0.5))


def test_ties_keep_input_order_and_empty_input_is_fine():
    targets = np.stack([np.eye(4)] * 3)
    np.testing.assert_array_equal(rank_grasps(np.ones(3), targets, np.eye(3)), [0, 1, 2])
    assert ranking_scores(np.zeros(0), np.zeros((0, 3, 3)), np.eye(3)).shape == (0,)
    with pytest.raises(ValueError):
        ranking_scores(np.ones(2), targets, np.eye(3))


def test_execution_order_puts_held_grasps_first_then_untested_then_failed():
    scores = np.array([0.5, 0.1, 0.3, 0.2, 0.4, 0.0])
    verified = np.array([1, -1, 0, 1, 0, -1], dtype=np.int8)
    # held (3: 0.2, 0: 0.5), untested (2: 0.3, 4: 0.4), failed (5: 0.0, 1: 0.1), each group by score
    np.testing.assert_array_equal(execution_order(scores, verified), [3, 0, 2, 4, 5, 1])
    np.testing.assert_array_equal(execution_order(scores, verified, verified_grasps="only"), [3, 0])
    np.testing.assert_array_equal(execution_order(scores, verified, verified_grasps="ignore"), np.argsort(scores))


def test_execution_order_without_outcomes_is_the_papers_ranking():
    rng = np.random.default_rng(0)
    scores = rng.random(50).round(1)  # ties too: both keep the input order among equal scores
    np.testing.assert_array_equal(execution_order(scores, np.zeros(50, dtype=np.int8)),
                                  np.argsort(scores, kind="stable"))


def test_execution_order_refuses_bad_arguments():
    with pytest.raises(ValueError, match="verified_grasps"):
        execution_order(np.zeros(2), np.zeros(2), verified_grasps="best")
    with pytest.raises(ValueError, match="3 verification outcomes for 2 scores"):
        execution_order(np.zeros(2), np.zeros(3))
