"""Labelled feedback as training data for the reward models, in two shapes.

Every type becomes either a regression item (a weighted set of (s, a) pairs whose weighted sum of
predicted rewards is regressed onto a target: ratings, descriptions) or a pairwise item (two such
sets and the probability that the first is better: comparisons, corrections, demonstrations,
descriptive preferences). "equal" answers are ties (probability 0.5), never a side.

Items keep raw (unstandardised) features padded to a fixed number of pairs, so the encoder's
standardisation can change between training rounds without rebuilding the data.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from learner_client.reward.model import FeatureEncoder
from protocol import (
    Description,
    DescriptivePreference,
    FeedbackType,
    Preference,
    Query,
    Reply,
    Segment,
    SimState,
)
from protocol.kinds import KINDS, Training, answered_items, asked_items, kind_of

PREFERENCE_TARGET = {Preference.FIRST: 1.0, Preference.SECOND: 0.0, Preference.EQUAL: 0.5}
"""Probability that the first is better, for each answer."""

RandomRollout = Callable[[SimState, int], Segment]
"""Random behaviour of a given length from a start state (demonstrations are preferred over it)."""


def rating_target(rating: int) -> float:
    """A 1-10 rating mapped onto [-1, 1]: the regression target of the segment's mean reward."""
    return (rating - 5.5) / 4.5


@dataclass
class PairSet:
    """A weighted set of (s, a) pairs: ``features`` ``(P, d)`` raw, ``weights`` ``(P,)``."""

    features: np.ndarray
    weights: np.ndarray


@dataclass
class LabelledItems:
    """What one reply contributes: regression items ``(set, target)`` or pairwise items
    ``(first, second, p_first)``, and how many of its items carried no label (skipped, none found)."""

    regression: list[tuple[PairSet, float]] = field(default_factory=list)
    pairwise: list[tuple[PairSet, PairSet, float]] = field(default_factory=list)
    unlabelled: int = 0


def _segment_set(encoder: FeatureEncoder, segment: Segment, weight: float = 1.0) -> PairSet:
    features = encoder.raw(segment.observations, segment.actions)
    return PairSet(features, np.full(len(features), weight, dtype=np.float32))


def _description_set(encoder: FeatureEncoder, description: Description) -> PairSet:
    """The region a description describes: its clusters' means, weighted by how many of the
    described pairs fall in each, so the set's value is the mean predicted reward of the pairs."""
    rows = np.searchsorted(description.cluster_ids, description.assignments)
    counts = np.bincount(rows, minlength=len(description.cluster_ids)).astype(np.float32)
    features = encoder.raw(description.mean_observations, description.mean_actions)
    return PairSet(features, counts / max(counts.sum(), 1.0))


def _cluster_set(encoder: FeatureEncoder, description: Description, cluster_id: int) -> PairSet:
    """One described cluster alone: its mean (observation, action), as a description's item is."""
    row = description.row(cluster_id)
    features = encoder.raw(description.mean_observations[row : row + 1], description.mean_actions[row : row + 1])
    return PairSet(features, np.ones(1, np.float32))


def _judged_sets(encoder: FeatureEncoder, judged: DescriptivePreference) -> tuple[PairSet, PairSet]:
    """What a descriptive preference judged: the two named clusters, or else the two regions."""
    if judged.first_cluster is None or judged.second_cluster is None:
        return _description_set(encoder, judged.first), _description_set(encoder, judged.second)
    first = _cluster_set(encoder, judged.first, judged.first_cluster)
    return first, _cluster_set(encoder, judged.second, judged.second_cluster)


Labeller = Callable[[Query, Reply, FeatureEncoder, LabelledItems, RandomRollout | None], None]
"""Adds the training items of one answered query of its type to ``LabelledItems``."""


def labelled_items(
    query: Query, reply: Reply, encoder: FeatureEncoder, random_rollout: RandomRollout | None = None
) -> LabelledItems:
    """Turn one answered query into training items (each type's ``LABELLERS`` entry).

    Raises:
        ValueError: the reply does not belong to the query (another id, type or item count), or a
            demonstration arrives without ``random_rollout`` to pair it with.
    """
    if reply.query_id != query.query_id:  # same type and count is not enough: these would label other segments
        raise ValueError(f"the reply answers query {reply.query_id!r}, not {query.query_id!r}")
    try:
        asked, answered = kind_of(query), kind_of(reply)
    except KeyError as error:
        raise ValueError(str(error.args[0])) from None
    if asked is not answered:
        raise ValueError(f"a {type(reply).__name__} does not answer a {type(query).__name__}")
    if len(asked_items(query)) != len(answered_items(reply)):
        raise ValueError(f"the reply has {len(answered_items(reply))} items for {len(asked_items(query))} asked")
    items = LabelledItems()
    LABELLERS[asked.feedback_type](query, reply, encoder, items, random_rollout)
    return items


def _rating_items(query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, _: Any) -> None:
    for segment, rating in zip(query.segments, reply.ratings, strict=True):
        if rating is None:
            items.unlabelled += 1
            continue
        items.regression.append((_segment_set(encoder, segment, 1.0 / len(segment)), rating_target(rating)))


def _comparison_items(query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, _: Any) -> None:
    for (first, second), preference in zip(query.pairs, reply.preferences, strict=True):
        if preference is None:
            items.unlabelled += 1
            continue
        items.pairwise.append(
            (_segment_set(encoder, first), _segment_set(encoder, second), PREFERENCE_TARGET[preference])
        )


def _correction_items(query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, _: Any) -> None:
    for segment, correction in zip(query.segments, reply.corrections, strict=True):
        if correction is None or correction.segment is None:  # skipped, or no better behaviour found
            items.unlabelled += 1
            continue
        items.pairwise.append((_segment_set(encoder, correction.segment), _segment_set(encoder, segment), 1.0))


def _demonstration_items(
    query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, random_rollout: RandomRollout | None
) -> None:
    if random_rollout is None:
        raise ValueError("demonstrations need a random_rollout to be compared with")
    for start, demonstration in zip(query.starts, reply.demonstrations, strict=True):
        if demonstration is None:
            items.unlabelled += 1
            continue
        # random behaviour from the same start state, not from a fresh reset
        random_segment = random_rollout(start, len(demonstration))
        items.pairwise.append((_segment_set(encoder, demonstration), _segment_set(encoder, random_segment), 1.0))


def _description_items(query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, _: Any) -> None:
    for description in reply.descriptions:
        if description is None:
            items.unlabelled += 1
            continue
        features = encoder.raw(description.mean_observations, description.mean_actions)
        for row, reward in zip(features, description.rewards, strict=True):
            items.regression.append((PairSet(row[None], np.ones(1, np.float32)), float(reward)))


def _descriptive_preference_items(
    query: Any, reply: Any, encoder: FeatureEncoder, items: LabelledItems, _: Any
) -> None:
    for judged in reply.preferences:
        if judged is None:
            items.unlabelled += 1
            continue
        first, second = _judged_sets(encoder, judged)
        items.pairwise.append((first, second, PREFERENCE_TARGET[judged.preference]))


LABELLERS: dict[FeedbackType, Labeller] = {
    FeedbackType.RATING: _rating_items,
    FeedbackType.COMPARISON: _comparison_items,
    FeedbackType.DEMONSTRATION: _demonstration_items,
    FeedbackType.CORRECTION: _correction_items,
    FeedbackType.DESCRIPTION: _description_items,
    FeedbackType.DESCRIPTIVE_PREFERENCE: _descriptive_preference_items,
}
"""How the learner labels each feedback type: ratings and descriptions regress, the rest compare two sides
(the kinds table's ``training``)."""


class _Column:
    """A growing ``(N, P, d)`` features / ``(N, P)`` weights store, padded to ``P`` pairs."""

    def __init__(self, max_pairs: int, dim: int) -> None:
        self.max_pairs, self.dim, self.size = max_pairs, dim, 0
        self.features = np.zeros((64, max_pairs, dim), dtype=np.float32)
        self.weights = np.zeros((64, max_pairs), dtype=np.float32)

    def check(self, pairs: PairSet) -> None:
        """Raise ``ValueError`` unless ``pairs`` fits a row (checked before any row is written)."""
        n = len(pairs.weights)
        if pairs.features.shape != (n, self.dim) or pairs.weights.shape != (n,):
            raise ValueError(
                f"a set needs features (P, {self.dim}) and weights (P,), got {pairs.features.shape} and "
                f"{pairs.weights.shape}"
            )
        if n > self.max_pairs:
            raise ValueError(f"a set of {n} pairs is longer than the {self.max_pairs} stored")

    def append(self, pairs: PairSet) -> None:
        self.check(pairs)
        if self.size == len(self.features):
            self.features = np.concatenate([self.features, np.zeros_like(self.features)])
            self.weights = np.concatenate([self.weights, np.zeros_like(self.weights)])
        n = len(pairs.weights)
        self.features[self.size, :n] = pairs.features
        self.weights[self.size, :n] = pairs.weights
        self.size += 1


class TypeDataset:
    """All labelled items of one feedback type (thread-safe appends; reads take a snapshot).

    Args:
        feedback_type: the type; decides regression or pairwise.
        max_pairs: most (s, a) pairs in one set (the segment length).
        dim: raw feature length.
    """

    def __init__(self, feedback_type: FeedbackType, max_pairs: int, dim: int) -> None:
        self.feedback_type = feedback_type
        self.pairwise = KINDS[feedback_type].training is Training.PAIRWISE
        self._first = _Column(max_pairs, dim)
        self._second = _Column(max_pairs, dim) if self.pairwise else None
        self._targets: list[float] = []
        self._lock = threading.Lock()
        self.unlabelled = 0
        """Items answered without a label (skipped, or no better behaviour found)."""

    def __len__(self) -> int:
        return len(self._targets)

    def add(self, items: LabelledItems) -> int:
        """Append ``items``, all or none; return how many were added.

        Raises:
            ValueError: items of the other shape, or a set that does not fit (wrong feature length,
                more than ``max_pairs`` pairs). Nothing is added then: a half-appended pairwise item
                would shift every later first set against its second set and target.
        """
        with self._lock:
            if self.pairwise:
                if items.regression:
                    raise ValueError(f"{self.feedback_type.value} takes pairwise items")
                assert self._second is not None
                for first, second, _ in items.pairwise:
                    self._first.check(first)
                    self._second.check(second)
                for first, second, target in items.pairwise:
                    self._first.append(first)
                    self._second.append(second)
                    self._targets.append(target)
                added = len(items.pairwise)
            else:
                if items.pairwise:
                    raise ValueError(f"{self.feedback_type.value} takes regression items")
                for pairs, _ in items.regression:
                    self._first.check(pairs)
                for pairs, target in items.regression:
                    self._first.append(pairs)
                    self._targets.append(target)
                added = len(items.regression)
            self.unlabelled += items.unlabelled
            return added

    def arrays(self) -> dict[str, np.ndarray]:
        """A consistent view of the data: ``x1`` ``(N, P, d)``, ``w1`` ``(N, P)``, ``y`` ``(N,)``,
        and ``x2``, ``w2`` for pairwise types (views of the stored rows: do not write)."""
        with self._lock:
            n = len(self._targets)
            out = {
                "x1": self._first.features[:n],
                "w1": self._first.weights[:n],
                "y": np.asarray(self._targets, dtype=np.float32),
            }
            if self._second is not None:
                out["x2"], out["w2"] = self._second.features[:n], self._second.weights[:n]
            return out
