"""How well each type's reward model explains the feedback: the gates of the joint reward.

A type's model can be confidently wrong where its data does not reach. Measured on HalfCheetah-v5
(``bench/results/learning/diagnosis.md``): after 100k steps the rating model, trained only on the
agent's own poor segments (nearly all rated 1-2), scored expert behaviour 21 standard deviations
*below* the agent's, with the smallest spread over its masks of all six types, so inverse-variance
weighting gave it the largest weight (0.41) and the joint reward ranked the expert below the agent.

So every labelled item of every type is a test of every model: item ``(A, B, p)`` asks whether the
model values A above B when ``p > 0.5``; regression items ask whether the model orders the targets.
A type's **quality** is its mean agreement over the datasets (in [-1, 1]: 1 always right, 0
chance), each dataset weighing the same. Its own items count only where it did not train on them
(the trainer's early-stopping hold-out); other types' items it never trains on. The gate of a type
is ``max(quality, 0)``: a model that orders the feedback no better than chance gets no say.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

import numpy as np
import torch

from learner_client.reward.model import TypedRewardNet
from protocol import FeedbackType

MIN_ITEMS = 3
"""Informative items (or pairs of items) a dataset needs to count."""
MAX_PAIRS = 2048
"""(s, a) pairs of each dataset's latest items used, per side: about 40 segments, or hundreds of
descriptions. Scoring is every type times every mask (24 passes): measured on two busy cores,
128 items of each of six datasets took 10 s a round, as long as the training itself."""


def pairwise_agreement(first: np.ndarray, second: np.ndarray, p_first: np.ndarray) -> float | None:
    """Mean of ``sign(first - second) * sign(p_first - 0.5)`` over items that are not ties."""
    decided = p_first != 0.5
    if decided.sum() < MIN_ITEMS:
        return None
    return float(np.mean(np.sign(first - second)[decided] * np.sign(p_first - 0.5)[decided]))


def regression_agreement(values: np.ndarray, targets: np.ndarray) -> float | None:
    """Kendall's tau-a between predicted values and targets, over pairs of items whose targets differ."""
    dv = np.sign(values[:, None] - values[None, :])
    dt = np.sign(targets[:, None] - targets[None, :])
    informative = np.triu(dt != 0, k=1)
    if informative.sum() < MIN_ITEMS:
        return None
    return float(np.mean((dv * dt)[informative]))


def _set_values(net: TypedRewardNet, x: np.ndarray, w: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Every type's value of each set, averaged over its masks, ``(T, N)``. Only pairs of non-zero
    weight are scored: a description's few clusters are padded to the segment length."""
    n, p, _ = x.shape
    weights = w.reshape(-1)
    used = np.flatnonzero(weights)
    features = (x.reshape(n * p, -1)[used] - mean) / std
    with torch.inference_mode():
        rewards = net.predict(torch.from_numpy(features.astype(np.float32))).mean(dim=1).numpy()  # (T, pairs)
    values = np.zeros((len(rewards), n))
    for t, row in enumerate(rewards):
        values[t] = np.bincount(used // p, weights=row * weights[used], minlength=n)
    return values


def latest_rows(weights: np.ndarray) -> np.ndarray:
    """Indices of the latest items whose (s, a) pairs add up to at most ``MAX_PAIRS`` (at least one)."""
    pairs = (weights > 0).sum(axis=1)[::-1]
    count = max(int(np.searchsorted(np.cumsum(pairs), MAX_PAIRS, side="right")), 1)
    return np.arange(len(weights))[::-1][:count][::-1].copy()


def validation_quality(
    net: TypedRewardNet,
    trained: tuple[FeedbackType, ...],
    datasets: Mapping[FeedbackType, Mapping[str, np.ndarray]],
    held_out: Mapping[FeedbackType, np.ndarray],
    mean: np.ndarray,
    std: np.ndarray,
    own_items: bool = True,
    on: Collection[FeedbackType] | None = None,
) -> dict[FeedbackType, float | None]:
    """Each trained type's mean agreement over the datasets it can be tested on (None: none).

    Args:
        net: the trained types' models, stacked in the order of ``trained``.
        datasets: every type's arrays (``TypeDataset.arrays``).
        held_out: per type, the boolean mask of its items its own model did not train on.
        mean, std: the feature standardisation the models were trained with.
        own_items: also test each model on its own type's held-out items. Off, a model is judged by
            the other types' feedback only: on HalfCheetah the demonstration model passed its own
            items (expert over random) at 0.84 while it ranked the agent's segments backwards
            (``diagnosis.md``, H3 and H4).
        on: the types whose items test the models (None: all). A model that orders the agent's
            own segments well can still rank an expert's below them, off the data it learnt from;
            only the former is what the agent learns from (``diagnosis.md``, H9e).
    """
    scores: dict[FeedbackType, list[float]] = {t: [] for t in trained}
    for data_type, arrays in datasets.items():
        if on is not None and data_type not in on:
            continue
        rows = latest_rows(arrays["w1"])
        if len(rows) == 0:
            continue
        targets = arrays["y"][rows]
        first = _set_values(net, arrays["x1"][rows], arrays["w1"][rows], mean, std)
        second = _set_values(net, arrays["x2"][rows], arrays["w2"][rows], mean, std) if "x2" in arrays else None
        own = np.asarray(held_out.get(data_type, np.zeros(len(arrays["y"]), bool)))[rows]
        for t, model_type in enumerate(trained):
            if model_type is data_type and not own_items:
                continue
            keep = own if model_type is data_type else np.ones(len(rows), dtype=bool)
            if second is not None:
                score = pairwise_agreement(first[t][keep], second[t][keep], targets[keep])
            else:
                score = regression_agreement(first[t][keep], targets[keep])
            if score is not None:
                scores[model_type].append(score)
    return {t: (float(np.mean(s)) if s else None) for t, s in scores.items()}


def gates(quality: Mapping[FeedbackType, float | None], trained: tuple[FeedbackType, ...]) -> np.ndarray:
    """``(T,)`` weights of the trained types: ``max(quality, 0)``; a type that could not be tested
    gets the mean gate of those that could (no evidence for or against it); if every gate is 0, all
    are 1 (nothing is validated yet, and a zero reward would teach nothing)."""
    values = [quality.get(t) for t in trained]
    tested = [max(q, 0.0) for q in values if q is not None]
    default = float(np.mean(tested)) if tested else 1.0
    result = np.array([default if q is None else max(q, 0.0) for q in values])
    return result if result.sum() > 0 else np.ones(len(trained))
