"""Validation quality: agreement of a model's values with the feedback's orderings, and the gates."""

from __future__ import annotations

import numpy as np

from learner_client.reward.model import TypedRewardNet
from learner_client.reward.validation import (
    MAX_PAIRS,
    gates,
    latest_rows,
    pairwise_agreement,
    regression_agreement,
    validation_quality,
)
from protocol import FeedbackType
from tests.support.rewards import linear_model

R, C, D = FeedbackType.RATING, FeedbackType.COMPARISON, FeedbackType.DEMONSTRATION


def test_pairwise_agreement_counts_right_minus_wrong_and_ignores_ties() -> None:
    first = np.array([2.0, 0.0, 5.0, 1.0, 3.0])
    second = np.array([1.0, 1.0, 4.0, 0.0, 9.0])
    p_first = np.array([1.0, 0.0, 1.0, 0.0, 0.5])  # right, right, right, wrong, tie
    assert pairwise_agreement(first, second, p_first) == (3 - 1) / 4


def test_pairwise_agreement_needs_enough_decided_items() -> None:
    assert pairwise_agreement(np.ones(3), np.zeros(3), np.array([1.0, 0.5, 0.5])) is None


def test_regression_agreement_is_kendalls_tau_over_pairs_with_different_targets() -> None:
    targets = np.array([1.0, 2.0, 3.0, 3.0])
    assert regression_agreement(targets * 10, targets) == 1.0
    assert regression_agreement(-targets, targets) == -1.0
    assert regression_agreement(np.array([1.0, 2.0, 4.0, 3.0]), targets) == 1.0  # the 3-3 pair does not count
    assert regression_agreement(np.ones(4), np.ones(4)) is None


def test_gates_clip_at_zero_and_fall_back_to_ones_when_nothing_validates() -> None:
    np.testing.assert_allclose(gates({R: -0.3, C: 0.6}, (R, C)), [0.0, 0.6])
    np.testing.assert_allclose(gates({R: -0.3, C: 0.0}, (R, C)), [1.0, 1.0])


def test_an_untested_type_gets_the_mean_gate_of_the_tested_ones() -> None:
    np.testing.assert_allclose(gates({R: 0.2, C: 0.6, D: None}, (R, C, D)), [0.2, 0.6, 0.4])
    np.testing.assert_allclose(gates({R: None}, (R,)), [1.0])


def test_the_latest_items_are_taken_up_to_the_pair_budget() -> None:
    weights = np.zeros((6, 50))
    weights[:, :40] = 1.0  # 40 pairs an item
    weights[5, :] = 1.0  # the latest has 50
    rows = latest_rows(weights)
    assert rows.tolist() == list(range(6 - len(rows), 6))  # the latest, in order
    assert (weights[rows] > 0).sum() <= MAX_PAIRS or len(rows) == 1
    assert latest_rows(np.zeros((0, 50))).tolist() == []
    huge = np.ones((3, MAX_PAIRS + 1))
    assert latest_rows(huge).tolist() == [2]  # one item even past the budget


def test_a_model_can_be_judged_by_the_other_types_feedback_only() -> None:
    """H3/H4 of the HalfCheetah diagnosis: the demonstration model passed its own items (expert over
    random) while it ranked the agent's segments backwards. Here it is right on its own items and
    wrong on the comparisons: counted with its own items it looks like chance (0), judged by the
    others only it is always wrong (-1) and its gate closes."""
    net = TypedRewardNet([linear_model(np.array([[1.0, 0.0]] * 4))]).eval()  # values feature 0
    rng = np.random.default_rng(0)

    def pairs(n: int, first_better_on: int) -> dict[str, np.ndarray]:
        x1, x2 = rng.normal(size=(n, 1, 2)), rng.normal(size=(n, 1, 2))
        return {"x1": x1, "w1": np.ones((n, 1)), "x2": x2, "w2": np.ones((n, 1)),
                "y": (x1[:, 0, first_better_on] > x2[:, 0, first_better_on]).astype(np.float64)}  # fmt: skip

    datasets = {D: pairs(20, first_better_on=0), C: pairs(20, first_better_on=1)}
    datasets[C]["x2"][..., 0] = datasets[C]["x1"][..., 0] + np.where(datasets[C]["y"] > 0.5, 1.0, -1.0)[:, None]
    held_out = {D: np.ones(20, dtype=bool), C: np.zeros(20, dtype=bool)}
    zero, one = np.zeros(2), np.ones(2)
    with_own = validation_quality(net, (D,), datasets, held_out, zero, one)
    others_only = validation_quality(net, (D,), datasets, held_out, zero, one, own_items=False)
    assert with_own[D] == 0.0 and others_only[D] == -1.0
    assert gates(others_only, (D,)).tolist() == [1.0]  # nothing validates: all alike (gates' fallback)


def test_the_gates_can_be_measured_on_some_types_items_only() -> None:
    """H9e: judged on the agent's own segments only (comparisons here), a model that orders the
    demonstrations' expert-against-agent items right but the agent's segments wrong is wrong."""
    net = TypedRewardNet([linear_model(np.array([[1.0, 0.0]] * 4))] * 2).eval()  # two types, both value feature 0
    rng = np.random.default_rng(1)
    x1, x2 = rng.normal(size=(20, 1, 2)), rng.normal(size=(20, 1, 2))
    right = {"x1": x1, "w1": np.ones((20, 1)), "x2": x2, "w2": np.ones((20, 1)),
             "y": (x1[:, 0, 0] > x2[:, 0, 0]).astype(np.float64)}  # fmt: skip
    wrong = {**right, "y": 1.0 - right["y"]}
    datasets, held_out = {D: right, C: wrong}, {D: np.ones(20, dtype=bool), C: np.ones(20, dtype=bool)}
    zero, one = np.zeros(2), np.ones(2)
    everything = validation_quality(net, (D, C), datasets, held_out, zero, one)
    agent_only = validation_quality(net, (D, C), datasets, held_out, zero, one, on=(C, R))
    assert everything == {D: 0.0, C: 0.0} and agent_only == {D: -1.0, C: -1.0}
    assert validation_quality(net, (D, C), datasets, held_out, zero, one, on=(R,)) == {D: None, C: None}
