"""The survival shift, learnt from the answers: the level of the joint reward that explains them.

The joint reward is standardised over the agent's own behaviour, so its mean is 0 and a step alive is worth
nothing on average; in environments that end an episode on a fall that teaches the agent to fall
(``config.REWARD_SHIFT``). A fixed shift is a guess. But the answers carry the level wherever a segment is cut
short by the episode's end: the oracle values a segment by its (discounted) return, so of two segments the
shorter loses what its missing steps would have paid. If the true reward is ``sigma * J + mu`` in the joint
reward ``J``'s units, a segment's value is ``sigma * sum(J) + mu * length``; fitting each answer's
dependence on ``sum(J)`` and on ``length`` gives ``mu / sigma``: the shift that makes a step of the joint reward
worth what the answers say being alive is worth, in the joint reward's std.

- Comparisons and corrections (both sides sums of per-step rewards): ``P(first) = sigmoid(a * d_sum + b * d_len)``,
  a logistic fit without intercept on the pairs of unequal lengths; level ``b / a``.
- Ratings (a bin of the segment's value): ``rating ~ a * sum + b * length + c``, least squares; level ``b / a``.
- Descriptions (a cluster's mean reward in the env's units): ``reward ~ a * J + b``; level ``b / a``.

Measured on finished Hopper-v5 mix runs (their last models, their comparisons only): fitted 4.73, 3.21 and 2.60
std against 5.72, 3.50 and 2.99 from regressing the true per-step reward on ``J`` (``diagnosis.md``, H9k).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from protocol import FeedbackType

MIN_INFORMATIVE = 10
"""Items whose lengths differ (pairs of unequal lengths; ratings of a length other than the most common one;
description rows) a source needs before its level counts."""

RECENT_ITEMS = 150
"""Each source's latest items only: the level is that of the agent's behaviour now, and scoring costs. With
six types' final models (Walker2d-v5, Hopper-v5 mixes) a fit took 0.9 CPU s (2.3 on the latest 300 of every type:
300 pairs of 50 steps are 30k scored rows); a 500k run publishes 20-40 snapshots."""

MAX_LEVEL = 10.0
"""Largest learnt shift either way, in std: beyond it one step alive would outweigh any behaviour."""

RIDGE = 1e-3
"""Keeps the logistic fit finite when every answer agrees with both regressors (separable data)."""

PAIRWISE_SEGMENTS = (FeedbackType.COMPARISON, FeedbackType.CORRECTION)
"""Pairwise types whose two sides are the segments' own steps (weight 1 each), so their lengths are the
segments'. Demonstrations face random behaviour of their own length, descriptive preferences compare cluster
means: neither has a length to learn from."""

JointOfFeatures = Callable[[np.ndarray], np.ndarray]
"""Raw features ``(N, d)`` -> the unshifted joint reward ``(N,)`` of the snapshot being published."""


@dataclass(frozen=True)
class LevelFit:
    """The learnt shift and what it came from.

    Attributes:
        level: the shift in the joint reward's std (None: no source had enough informative items, or none
            agreed in sign with the answers).
        sources: each source's own fit and its informative items, by type name.
    """

    level: float | None
    sources: dict[str, tuple[float, int]] = field(default_factory=dict)

    def levels(self) -> dict[str, float]:
        """Each source's own level, by type name."""
        return {name: level for name, (level, _) in self.sources.items()}


def _set_sums(joint: JointOfFeatures, features: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per padded set ``(N, P, d)`` / ``(N, P)``: the sum of the joint reward over its present pairs, and how many."""
    present = weights > 0
    values = joint(features[present].reshape(-1, features.shape[-1]))
    sums = np.zeros(len(features))
    np.add.at(sums, np.nonzero(present)[0], values)
    return sums, present.sum(axis=1).astype(np.float64)


def logistic_level(value_diff: np.ndarray, length_diff: np.ndarray, p_first: np.ndarray) -> tuple[float, int] | None:
    """``b / a`` of ``P(first) = sigmoid(a * value_diff + b * length_diff)`` (Newton's method), with the items
    of unequal lengths; None with too few of them or ``a <= 0`` (the joint reward ranks against the answers)."""
    informative = int(np.count_nonzero(length_diff))
    if informative < MIN_INFORMATIVE:
        return None
    x = np.stack([value_diff, length_diff], axis=1).astype(np.float64)
    scale = np.maximum(np.abs(x).max(axis=0), 1e-9)  # conditioning; the ratio is rescaled below
    x /= scale
    w = np.zeros(2)
    for _ in range(50):
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ w, -30, 30)))
        gradient = x.T @ (p - p_first) + RIDGE * w
        hessian = (x * (p * (1 - p))[:, None]).T @ x + RIDGE * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    a, b = w / scale
    return (float(b / a), informative) if a > 0 else None


def linear_level(values: np.ndarray, lengths: np.ndarray | None, targets: np.ndarray) -> tuple[float, int] | None:
    """``b / a`` of ``target ~ a * value + b * length + c`` (``lengths`` None: ``target ~ a * value + b``, every
    row informative); None with too few informative rows or ``a <= 0``."""
    if lengths is None:
        informative = len(values)
        x = np.stack([values, np.ones_like(values)], axis=1)
    else:
        common = np.bincount(lengths.astype(np.int64)).argmax() if len(lengths) else 0
        informative = int(np.count_nonzero(lengths != common))
        x = np.stack([values, lengths, np.ones_like(values)], axis=1)
    if informative < MIN_INFORMATIVE or len(values) <= x.shape[1]:
        return None
    (a, b, *_), *_ = np.linalg.lstsq(x.astype(np.float64), targets.astype(np.float64), rcond=None)
    return (float(b / a), informative) if a > 0 else None


def fit_level(joint: JointOfFeatures, datasets: Mapping[FeedbackType, Mapping[str, np.ndarray]]) -> LevelFit:
    """The shift the answers imply for the joint reward ``joint``, from each type's training items
    (``TypeDataset.arrays()``): each source's fit, each within ``MAX_LEVEL``, pooled by
    its informative items."""
    sources: dict[str, tuple[float, int]] = {}
    for feedback_type, arrays in datasets.items():
        recent = {k: v[-RECENT_ITEMS:] for k, v in arrays.items()}
        if not len(recent["y"]):
            continue
        fitted: tuple[float, int] | None = None
        if feedback_type in PAIRWISE_SEGMENTS:
            # Only pairs of unequal lengths carry the level (and identify both coefficients): the latest of them
            # alone are scored, half the cost where most segments run their full length, none for corrections.
            length_diff = (arrays["w1"] > 0).sum(axis=1) - (arrays["w2"] > 0).sum(axis=1)
            unequal = np.flatnonzero(length_diff)[-RECENT_ITEMS:]
            if len(unequal) < MIN_INFORMATIVE:
                continue
            first, first_len = _set_sums(joint, arrays["x1"][unequal], arrays["w1"][unequal])
            second, second_len = _set_sums(joint, arrays["x2"][unequal], arrays["w2"][unequal])
            fitted = logistic_level(first - second, first_len - second_len, arrays["y"][unequal])
        elif feedback_type is FeedbackType.RATING:
            sums, lengths = _set_sums(joint, recent["x1"], recent["w1"])
            fitted = linear_level(sums, lengths, recent["y"])
        elif feedback_type is FeedbackType.DESCRIPTION:
            sums, _ = _set_sums(joint, recent["x1"], recent["w1"])  # one pair per row
            fitted = linear_level(sums, None, recent["y"])
        if fitted is not None:  # one source's near-flat fit must not swamp the pool
            sources[feedback_type.value] = (float(np.clip(fitted[0], -MAX_LEVEL, MAX_LEVEL)), fitted[1])
    if not sources:
        return LevelFit(None, sources)
    levels = np.array([level for level, _ in sources.values()])
    counts = np.array([n for _, n in sources.values()], np.float64)
    return LevelFit(float((levels * counts).sum() / counts.sum()), sources)
