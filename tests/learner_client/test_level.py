"""The learnt survival shift: each source's fit recovers the level that answers about segments cut short imply,
refuses data that cannot identify it, and the pooled fit reads padded training items as the trainer keeps them."""

from __future__ import annotations

import numpy as np

from learner_client.reward.level import (
    MAX_LEVEL,
    MIN_INFORMATIVE,
    RECENT_ITEMS,
    fit_level,
    linear_level,
    logistic_level,
)
from protocol import FeedbackType

SIGMA, MU = 0.5, 1.5
"""The true per-step reward is ``SIGMA * J + MU`` in the joint reward ``J``'s units: the level is ``MU / SIGMA``."""
LEVEL = MU / SIGMA
STEPS = 50


def _segments(n: int, rng: np.random.Generator, cut: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """Per segment: the sum of its joint reward and its length (a share ``cut`` ended early by a fall)."""
    lengths = np.where(rng.random(n) < cut, rng.integers(5, STEPS, n), STEPS).astype(np.float64)
    centres = rng.normal(size=n)  # behaviour differs between segments, not only from step to step
    sums = np.array([(c + rng.normal(size=int(n_steps))).sum() for c, n_steps in zip(centres, lengths, strict=True)])
    return sums, lengths


def _value(sums: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    return SIGMA * sums + MU * lengths


def test_comparisons_of_segments_cut_short_give_the_level() -> None:
    rng = np.random.default_rng(0)
    (s1, l1), (s2, l2) = _segments(600, rng), _segments(600, rng)
    p = 1.0 / (1.0 + np.exp(-(_value(s1, l1) - _value(s2, l2)) / 3.0))  # a noisy (Boltzmann) teacher
    answers = (rng.random(600) < p).astype(np.float64)
    answers[np.abs(_value(s1, l1) - _value(s2, l2)) < 0.5] = 0.5  # near-ties said "equal"
    fitted = logistic_level(s1 - s2, l1 - l2, answers)
    assert fitted is not None
    level, informative = fitted
    assert abs(level - LEVEL) < 0.15 * LEVEL, level
    assert informative == int(np.count_nonzero(l1 != l2))


def test_without_segments_cut_short_or_with_a_reward_against_the_answers_there_is_no_level() -> None:
    rng = np.random.default_rng(1)
    (s1, _), (s2, _) = _segments(300, rng, cut=0.0), _segments(300, rng, cut=0.0)
    full = np.full(300, float(STEPS))
    answers = (s1 > s2).astype(np.float64)
    assert logistic_level(s1 - s2, full - full, answers) is None  # equal lengths: any level explains them
    (s1, l1), (s2, l2) = _segments(300, rng), _segments(300, rng)
    against = (_value(-s1, l1) > _value(-s2, l2)).astype(np.float64)  # the answers prefer lower joint reward
    assert logistic_level(s1 - s2, l1 - l2, against) is None
    few = np.zeros(300)
    few[: MIN_INFORMATIVE - 1] = 1.0
    assert logistic_level(s1 - s2, few, answers) is None


def test_ratings_and_descriptions_give_the_level_by_least_squares() -> None:
    rng = np.random.default_rng(2)
    sums, lengths = _segments(400, rng)
    values = _value(sums, lengths)
    bins = np.clip(np.floor(10 * (values - values.min()) / np.ptp(values)), 0, 9)  # a rating 1-10 of the value
    fitted = linear_level(sums, lengths, bins / 4.5 - 1.0)
    assert fitted is not None and abs(fitted[0] - LEVEL) < 0.2 * LEVEL, fitted
    steps = rng.normal(size=200)
    described = SIGMA * steps + MU + 0.05 * rng.normal(size=200)  # a cluster's mean reward, in the env's units
    fitted = linear_level(steps, None, described)
    assert fitted is not None and abs(fitted[0] - LEVEL) < 0.1 * LEVEL and fitted[1] == 200
    full = np.full(400, float(STEPS))
    assert linear_level(sums, full, bins) is None  # no length but the common one: nothing to learn from


def _padded(sums_of_rows: list[np.ndarray], pairs: int, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Sets as ``TypeDataset`` keeps them: raw features ``(N, P, d)`` whose feature 0 is the joint reward, weights
    ``(N, P)`` 0 on the padding, which holds features that would ruin every sum if they were read."""
    features = np.full((len(sums_of_rows), pairs, dim), 1e3, np.float32)
    weights = np.zeros((len(sums_of_rows), pairs), np.float32)
    for i, steps in enumerate(sums_of_rows):
        features[i, : len(steps), 0] = steps
        features[i, : len(steps), 1:] = 0.0
        weights[i, : len(steps)] = 1.0
    return features, weights


def test_the_pooled_level_reads_padded_items_and_weighs_each_source_by_its_informative_items() -> None:
    rng = np.random.default_rng(3)
    n = 400
    lengths = [STEPS if rng.random() > 0.4 else int(rng.integers(5, STEPS)) for _ in range(2 * n)]
    steps = [rng.normal(loc=rng.normal(), size=k) for k in lengths]
    x1, w1 = _padded(steps[:n], STEPS)
    x2, w2 = _padded(steps[n:], STEPS)
    v1 = np.array([_value(s.sum(), len(s)) for s in steps[:n]])
    v2 = np.array([_value(s.sum(), len(s)) for s in steps[n:]])
    comparisons = {"x1": x1, "w1": w1, "x2": x2, "w2": w2, "y": (v1 > v2).astype(np.float32)}
    described = rng.normal(size=60)
    dx, dw = _padded([np.array([v]) for v in described], 1)
    descriptions = {"x1": dx, "w1": dw, "y": (SIGMA * described + MU).astype(np.float32)}
    demonstrations = {"x1": x1, "w1": w1, "x2": x2, "w2": w2, "y": np.ones(n, np.float32)}  # no length to learn from

    def joint(raw: np.ndarray) -> np.ndarray:
        assert (raw < 1e3).all(), "padding was scored"
        return raw[:, 0]

    fit = fit_level(joint, {FeedbackType.COMPARISON: comparisons, FeedbackType.DESCRIPTION: descriptions,
                            FeedbackType.DEMONSTRATION: demonstrations})  # fmt: skip
    assert set(fit.sources) == {"comparison", "description"} and set(fit.levels()) == set(fit.sources)
    (c_level, c_items), (d_level, d_items) = fit.sources["comparison"], fit.sources["description"]
    unequal = sum(lengths[i] != lengths[n + i] for i in range(n))
    assert unequal > RECENT_ITEMS and d_items == 60 and c_items == RECENT_ITEMS  # the latest pairs of unequal lengths
    assert fit.level is not None and abs(fit.level - LEVEL) < 0.15 * LEVEL
    assert np.isclose(fit.level, (c_level * c_items + d_level * d_items) / (c_items + d_items))
    assert fit_level(joint, {FeedbackType.DEMONSTRATION: demonstrations}).level is None


def test_a_source_whose_fit_runs_away_is_bounded() -> None:
    rng = np.random.default_rng(4)
    steps = rng.normal(size=100)
    nearly_flat = 1e-6 * steps + 1.0  # the joint reward barely moves what is described: b / a ~ 1e6
    dx, dw = _padded([np.array([v]) for v in steps], 1)
    fit = fit_level(lambda raw: raw[:, 0], {FeedbackType.DESCRIPTION: {"x1": dx, "w1": dw, "y": nearly_flat}})
    assert fit.level == MAX_LEVEL
