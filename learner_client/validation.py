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

from collections.abc import Mapping

import numpy as np
import torch

from learner_client.losses import set_values
from learner_client.reward_model import MaskedMLP
from protocol import FeedbackType

MIN_ITEMS = 3
"""Informative items (or pairs of items) a dataset needs to count."""
MAX_ITEMS = 256
"""Latest items of each dataset used (bounds the cost: about 0.1-0.3 s a round for six types)."""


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


def _values(model: MaskedMLP, x: np.ndarray, w: np.ndarray, mean: torch.Tensor, std: torch.Tensor) -> np.ndarray:
    """Each set's value under the model, averaged over its masks, ``(N,)``."""
    features = (torch.from_numpy(x) - mean) / std  # (N, P, d)
    masks = model.n_masks
    with torch.inference_mode():
        rewards = model(features.reshape(1, -1, features.shape[-1]).expand(masks, -1, -1))
        return set_values(rewards.reshape(masks, *w.shape), torch.from_numpy(w)).mean(dim=0).numpy()


def agreement(
    model: MaskedMLP, arrays: Mapping[str, np.ndarray], rows: np.ndarray, mean: torch.Tensor, std: torch.Tensor
) -> float | None:
    """The model's agreement with one dataset's items ``rows`` (None: too few informative ones)."""
    if len(rows) == 0:
        return None
    first = _values(model, arrays["x1"][rows], arrays["w1"][rows], mean, std)
    targets = arrays["y"][rows]
    if "x2" in arrays:
        second = _values(model, arrays["x2"][rows], arrays["w2"][rows], mean, std)
        return pairwise_agreement(first, second, targets)
    return regression_agreement(first, targets)


def validation_quality(
    models: Mapping[FeedbackType, MaskedMLP],
    datasets: Mapping[FeedbackType, Mapping[str, np.ndarray]],
    held_out: Mapping[FeedbackType, np.ndarray],
    mean: torch.Tensor,
    std: torch.Tensor,
) -> dict[FeedbackType, float | None]:
    """Each model's mean agreement over the datasets it can be tested on (None: none).

    Args:
        models: the trained types' models.
        datasets: every type's arrays (``TypeDataset.arrays``).
        held_out: per type, the boolean mask of its items its own model did not train on.
        mean, std: the feature standardisation the models were trained with.
    """
    quality: dict[FeedbackType, float | None] = {}
    for model_type, model in models.items():
        scores = []
        for data_type, arrays in datasets.items():
            n = len(arrays["y"])
            rows = np.arange(n) if data_type is not model_type else np.flatnonzero(held_out.get(data_type, []))
            score = agreement(model, arrays, rows[-MAX_ITEMS:], mean, std)
            if score is not None:
                scores.append(score)
        quality[model_type] = float(np.mean(scores)) if scores else None
    return quality


def gates(quality: Mapping[FeedbackType, float | None], trained: tuple[FeedbackType, ...]) -> np.ndarray:
    """``(T,)`` weights of the trained types: ``max(quality, 0)``; a type that could not be tested
    gets the mean gate of those that could (no evidence for or against it); if every gate is 0, all
    are 1 (nothing is validated yet, and a zero reward would teach nothing)."""
    values = [quality.get(t) for t in trained]
    tested = [max(q, 0.0) for q in values if q is not None]
    default = float(np.mean(tested)) if tested else 1.0
    result = np.array([default if q is None else max(q, 0.0) for q in values])
    return result if result.sum() > 0 else np.ones(len(trained))
