"""What to ask next: which feedback type, and about which segments.

Types: random, round robin, a fixed mix, or uncertainty-driven. The uncertainty of a type is the
spread of its own masks' predictions on candidate behaviour, in units of that type's own running
std, so ratings (MSE onto [-1, 1]) and preferences (Bradley-Terry utilities) are compared on one
scale (the authors compared raw uncertainties across types). A type with no model yet is asked
first. An optional cost per type divides its score (a demonstration costs a person more than a
rating); optionally its yield, the training items one answered item gives (a description labels
every cluster its segment covers), multiplies it; optionally its progress, how far its uncertainty
fell while it was asked (``UncertaintyProgress``): a type whose answers do not lower it stops
taking the budget.

Segments: random, or ensemble disagreement within the chosen type's model (spread of the predicted
segment return for single-segment types, of the preference probability for pairs), among a random
candidate subset ``oversample`` times larger than needed.
"""

from __future__ import annotations

import zipfile
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.files import quarantine, save_npz
from learner_client.config import SegmentChoice, TypeChoice
from learner_client.reward.joint import JointReward, RewardSnapshot
from learner_client.segments import RecordedSegment
from protocol import (
    ComparisonQuery,
    CorrectionQuery,
    DemonstrationQuery,
    DescriptionQuery,
    DescriptivePreferenceQuery,
    FeedbackType,
    Query,
    RatingQuery,
)
from protocol.kinds import KINDS

GATE_FLOOR = 0.05
"""Least weight of a type's uncertainty in the choice: a type whose model does not validate yet
(too few items, say) is still asked once the others are well known."""

PROGRESS_FLOOR = 0.1
"""Least progress factor: a type whose uncertainty stopped falling is still asked once every other
type's score is ten times lower (new behaviour may give it something to learn again)."""

PROGRESS_MIN_ITEMS = 32
"""Items a type must have been asked since a reference before its progress is measured from it: four
queries, so that the first answers after a reference do not decide the factor alone."""


class PredictionCache:
    """Per segment and reward-model version: each trained type's predicted return under every mask
    ``(T, M)`` and the mean over its steps of the spread across masks ``(T,)``. Each segment is
    scored once per model version however often it is a candidate (selection runs in the feedback
    process's planner thread, between training rounds' publications: it must stay cheap)."""

    def __init__(self) -> None:
        self._version = -1
        self._entries: dict[int, tuple[RecordedSegment, np.ndarray, np.ndarray]] = {}  # keeps ids unique

    def get(
        self, joint_reward: JointReward, segments: Sequence[RecordedSegment]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """``(T, M, N)`` returns and ``(T, N)`` spreads of ``segments``, or None before any model."""
        snapshot = joint_reward.snapshot
        if snapshot is None or not segments:
            return None
        if snapshot.version != self._version:
            self._version, self._entries = snapshot.version, {}
        missing = [s for s in segments if id(s) not in self._entries]
        if missing:
            observations = np.concatenate([s.segment.observations for s in missing])
            actions = np.concatenate([s.segment.actions for s in missing])
            rewards = snapshot.predict(observations, actions)  # (T, M, total)
            returns, spread = _per_segment(rewards, np.array([len(s.segment) for s in missing]))
            for i, s in enumerate(missing):
                self._entries[id(s)] = (s, returns[:, :, i], spread[:, i])
        entries = [self._entries[id(s)] for s in segments]
        return np.stack([e[1] for e in entries], axis=-1), np.stack([e[2] for e in entries], axis=-1)


def _per_segment(rewards: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rewards ``(T, M, total)`` of segments of ``lengths`` laid end to end -> each segment's return under
    every mask ``(T, M, N)`` and the mean over its steps of the spread across masks ``(T, N)``."""
    starts = np.cumsum([0, *lengths[:-1]])
    returns = np.add.reduceat(rewards, starts, axis=2)
    spread = np.add.reduceat(rewards.std(axis=1), starts, axis=1) / lengths
    return returns, spread


def type_uncertainties(
    joint_reward: JointReward,
    candidates: Sequence[RecordedSegment],
    types: Sequence[FeedbackType],
    cache: PredictionCache | None = None,
) -> dict[FeedbackType, float]:
    """Each type's mean spread over its masks on the candidates' pairs, in units of the type's
    running std (inf: no model yet)."""
    result = dict.fromkeys(types, float("inf"))
    scored = _score_with_one_model(joint_reward, candidates, cache or PredictionCache())
    if scored is None:
        return result
    snapshot, scale, (_, spread) = scored
    for row, feedback_type in enumerate(snapshot.trained):
        if feedback_type in result:
            result[feedback_type] = float(spread[row].mean() / scale[row])
    return result


PROGRESS_DIR = "progress_references"
"""Where in a run directory ``--type-progress`` keeps its references (``UncertaintyProgress``)."""


@dataclass(frozen=True)
class ProgressReference:
    """A type's uncertainty on fixed segments when it had been asked ``asked`` items: the segments'
    steps concatenated, and each segment's length."""

    feedback_type: FeedbackType
    asked: int
    uncertainty: float
    observations: np.ndarray
    actions: np.ndarray
    lengths: np.ndarray

    @classmethod
    def of(
        cls, feedback_type: FeedbackType, asked: int, uncertainty: float, segments: Sequence[RecordedSegment]
    ) -> ProgressReference:
        return cls(
            FeedbackType(feedback_type),
            int(asked),
            float(uncertainty),
            np.concatenate([s.segment.observations for s in segments]).astype(np.float32),
            np.concatenate([s.segment.actions for s in segments]).astype(np.float32),
            np.array([len(s.segment) for s in segments]),
        )

    @property
    def file_name(self) -> str:
        return f"{self.feedback_type.value}_{self.asked}.npz"

    def save(self, directory: Path) -> None:
        save_npz(directory / self.file_name, feedback_type=self.feedback_type.value, asked=self.asked,
                 uncertainty=self.uncertainty, observations=self.observations, actions=self.actions,
                 lengths=self.lengths)  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> ProgressReference:
        with np.load(path) as data:
            return cls(FeedbackType(str(data["feedback_type"])), int(data["asked"]), float(data["uncertainty"]),
                       data["observations"], data["actions"], data["lengths"])  # fmt: skip

    def uncertainty_now(self, joint_reward: JointReward, tries: int = 3) -> float:
        """The type's uncertainty on these segments under the published model, as ``type_uncertainties``
        measures it (inf: no model of the type)."""
        for _ in range(tries):
            snapshot, scale = joint_reward.snapshot, joint_reward.scale()
            if snapshot is None or scale is None or self.feedback_type not in snapshot.trained:
                return float("inf")
            rewards = snapshot.predict(self.observations, self.actions)  # (T, M, total)
            if joint_reward.snapshot is snapshot:  # else a new model came meanwhile: read again
                row = snapshot.trained.index(self.feedback_type)
                return float(_per_segment(rewards, self.lengths)[1][row].mean() / scale[row])
        return float("inf")


class UncertaintyProgress:
    """How far each type's uncertainty fell while it was asked, as a factor in [``PROGRESS_FLOOR``, 1].

    An ensemble's spread falls about as 1 / sqrt(items) while its items inform it, so a type asked ``n``
    items since a reference at ``n_ref`` should be at ``sqrt(n_ref / n)`` of its uncertainty then. The factor
    is the share of that fall it achieved: 1 where it fell at least that fast, the floor where it did not
    fall. Each reference keeps the segments it was measured on, and the fall is measured on those same
    segments: on the agent's latest ones every type's uncertainty rises while the agent changes
    (HalfCheetah-v5, 0-30k steps: descriptions' from 2.05 to 2.48 while they took the budget). A type gets a
    new reference each time its items double, and is measured from the latest one with at most a quarter of
    its items (and ``PROGRESS_MIN_ITEMS`` back): an expected fall of at least half, which one model's noise
    does not fake (from half the items, 29 %, the factor of a 30k-step Walker2d-v5 run swung between the
    floor and 1 from one publication to the next). None yet (a young type): 1.

    Demonstrations and corrections set an expert's behaviour against the agent's: their answers need not
    lower their masks' disagreement on the agent's segments, and without this they kept the budget once they
    led (diagnosis.md, H9h: corrections took 1,251 of 1,451 scored items, their uncertainty flat at ~0.70).

    Args:
        directory: where the references are kept, one ``.npz`` each, so that a resumed run measures from
            them (None: in memory only); those found there are loaded.
    """

    def __init__(self, directory: Path | None = None) -> None:
        self.directory = directory
        self.references: dict[FeedbackType, list[ProgressReference]] = {}
        self._measured: dict[tuple[FeedbackType, int], tuple[int, float]] = {}
        """(type, reference's items) -> (model version, uncertainty on the reference then)."""
        found = sorted(directory.glob("*_*.npz")) if directory is not None and directory.is_dir() else []
        for path in found:
            if path.name.endswith(".partial.npz"):
                continue  # a write cut short: the reference is taken again at the next doubling
            try:
                reference = ProgressReference.load(path)
            except (OSError, ValueError, KeyError, zipfile.BadZipFile) as error:
                quarantine(path, f"not a progress reference: {error}")  # the type measures from its next one
                continue
            self.references.setdefault(reference.feedback_type, []).append(reference)
        for references in self.references.values():
            references.sort(key=lambda r: r.asked)

    def factors(
        self,
        joint_reward: JointReward,
        candidates: Sequence[RecordedSegment],
        uncertainties: Mapping[FeedbackType, float],
        asked: Mapping[FeedbackType, int],
    ) -> dict[FeedbackType, float]:
        """Each type's factor now (``uncertainties``: ``type_uncertainties`` on ``candidates``, which
        become a type's new reference when its items have doubled)."""
        result = {}
        for feedback_type, uncertainty in uncertainties.items():
            n = asked.get(feedback_type, 0)
            references = self.references.setdefault(feedback_type, [])
            result[feedback_type] = self._factor(joint_reward, n, references)
            fresh = not references or n >= 2 * references[-1].asked
            if fresh and n > 0 and candidates and np.isfinite(uncertainty) and uncertainty > 0:
                reference = ProgressReference.of(feedback_type, n, uncertainty, candidates)
                references.append(reference)
                if self.directory is not None:
                    reference.save(self.directory)
        return result

    def _factor(self, joint_reward: JointReward, asked: int, references: list[ProgressReference]) -> float:
        usable = [r for r in references if r.asked <= min(asked / 4, asked - PROGRESS_MIN_ITEMS)]
        if not usable:
            return 1.0
        reference = usable[-1]
        for old in usable[:-1]:  # a type's items only grow: the older ones are never used again
            references.remove(old)
            self._measured.pop((old.feedback_type, old.asked), None)
            if self.directory is not None:
                (self.directory / old.file_name).unlink(missing_ok=True)
        now = self._uncertainty(joint_reward, reference)
        if not np.isfinite(now):
            return 1.0  # no model of this type in this snapshot
        expected_fall = 1.0 - np.sqrt(reference.asked / asked)
        fall = 1.0 - now / reference.uncertainty
        return float(np.clip(fall / expected_fall, PROGRESS_FLOOR, 1.0))

    def _uncertainty(self, joint_reward: JointReward, reference: ProgressReference) -> float:
        """``reference.uncertainty_now``, once per published model (the planner asks at every query)."""
        snapshot = joint_reward.snapshot
        key = (reference.feedback_type, reference.asked)
        if snapshot is not None and (kept := self._measured.get(key)) is not None and kept[0] == snapshot.version:
            return kept[1]
        value = reference.uncertainty_now(joint_reward)
        if snapshot is not None:
            self._measured[key] = (snapshot.version, value)
        return value


def _score_with_one_model(
    joint_reward: JointReward, segments: Sequence[RecordedSegment], cache: PredictionCache, tries: int = 3
) -> tuple[RewardSnapshot, np.ndarray, tuple[np.ndarray, np.ndarray]] | None:
    """The current snapshot, its types' running std and ``cache.get``'s predictions, all of one model
    (None before any model). The trainer thread may publish another model meanwhile, with other types
    in other rows: then everything is read again."""
    for _ in range(tries):
        snapshot, scale = joint_reward.snapshot, joint_reward.scale()
        predictions = cache.get(joint_reward, segments)
        if joint_reward.snapshot is snapshot:
            if snapshot is None or scale is None or predictions is None:
                return None
            return snapshot, scale, predictions
    return None  # a new model at every try: the next planning round will see a settled one


@dataclass(frozen=True)
class TypeDecision:
    """One choice of the ``TypeChooser``: what it chose and what it weighed, for the run's log.

    Attributes:
        chosen: the type chosen.
        strategy: how it was chosen.
        reason: ``untrained first`` (a type without a model, in turn), ``below its floor`` (the
            type furthest below its share floor), ``highest score`` (the uncertainty choice),
            ``in turn`` (round robin), ``drawn`` (random, mix).
        uncertainties: each available type's uncertainty as given (inf: no model yet).
        weights: what each available type's uncertainty was multiplied by in its score (its gate,
            at least ``GATE_FLOOR``, times its yield and its progress where counted, over its cost);
            under ``mix``, its draw probability; empty for round robin and random.
        scores: uncertainty x weight of each available type (``uncertainty`` strategy only).
        progress: each available type's progress factor, where measured (``UncertaintyProgress``; part
            of its weight).
    """

    chosen: FeedbackType
    strategy: TypeChoice
    reason: str
    uncertainties: dict[FeedbackType, float] = field(default_factory=dict)
    weights: dict[FeedbackType, float] = field(default_factory=dict)
    scores: dict[FeedbackType, float] = field(default_factory=dict)
    progress: dict[FeedbackType, float] = field(default_factory=dict)


class TypeChooser:
    """Picks the next feedback type among ``types``; ``last`` is its latest ``TypeDecision``.

    Args:
        types: the types this run asks for.
        strategy: how to pick.
        mix: weights per type for ``mix`` (missing types weigh 0).
        costs: cost per type for ``uncertainty`` (default 1).
        seed: for the random choices.
        floor: each trained type's least share of the asked items (``uncertainty``; 0: none).

    Raises:
        ValueError: no types or a repeated one, a cost that is not positive and finite, or (``mix``)
            weights that are negative, not finite, all zero or for types not in ``types``.
    """

    def __init__(
        self,
        types: Sequence[FeedbackType],
        strategy: TypeChoice,
        mix: Mapping[FeedbackType, float] | None = None,
        costs: Mapping[FeedbackType, float] | None = None,
        seed: int = 0,
        floor: float = 0.0,
    ) -> None:
        if not types:
            raise ValueError("at least one feedback type is needed")
        self.types, self.strategy = tuple(FeedbackType(t) for t in types), TypeChoice(strategy)
        if not (np.isfinite(floor) and 0 <= floor * len(self.types) <= 1):
            raise ValueError(f"a type's share floor must be in [0, 1/{len(self.types)}] for {len(self.types)} types, "
                             f"got {floor}")  # fmt: skip
        self.floor = float(floor)
        if len(set(self.types)) != len(self.types):
            raise ValueError(f"each feedback type once, got {[t.value for t in self.types]}")
        self.costs = {t: float((costs or {}).get(t, 1.0)) for t in self.types}
        if not all(np.isfinite(c) and c > 0 for c in self.costs.values()):  # NaN passes "c <= 0" unnoticed
            raise ValueError(f"type costs must be positive and finite, got {self.costs}")
        weights = np.array([float((mix or {}).get(t, 0.0 if mix else 1.0)) for t in self.types])
        if self.strategy is TypeChoice.MIX:
            if mix and not set(mix) <= set(self.types):  # the weight of a type never asked would vanish silently
                raise ValueError(f"the mix weighs types this run does not ask for: {sorted(set(mix) - set(types))}")
            if not (np.isfinite(weights).all() and (weights >= 0).all() and weights.sum() > 0):
                raise ValueError(f"a mix needs finite, non-negative weights, not all zero, got {weights.tolist()}")
        self.weights = weights / weights.sum() if weights.sum() > 0 else np.full(len(self.types), 1 / len(self.types))
        self._rng = np.random.default_rng(seed)
        self._turn = 0
        self.last: TypeDecision | None = None
        """The latest choice and what it weighed (None before the first, or when none was possible)."""

    def choose(
        self,
        uncertainties: Mapping[FeedbackType, float] | None = None,
        available: Collection[FeedbackType] | None = None,
        gates: Mapping[FeedbackType, float] | None = None,
        asked: Mapping[FeedbackType, int] | None = None,
        yields: Mapping[FeedbackType, float] | None = None,
        progress: Mapping[FeedbackType, float] | None = None,
    ) -> FeedbackType | None:
        """The next type (``uncertainties`` from ``type_uncertainties``, for that strategy), among
        the ``available`` ones (those a live answerer serves; default all); None if none is.

        With a share ``floor`` and the items ``asked`` per type so far, a trained type whose share
        of the available types' items is below the floor goes first (the furthest below): a type
        the scores starve keeps enough feedback for its gate to measure it (diagnosis.md, H9).

        Under ``uncertainty``, each type's uncertainty is multiplied by its gate (``gates``, its
        validation quality, at least ``GATE_FLOOR``): the most uncertain of the types whose models
        explain the feedback. Without it, a type whose masks disagree most while its model orders
        the feedback no better than chance takes the budget (HalfCheetah: descriptive preferences got
        258 of 346 items at 100k steps, demonstrations, the best validated type, 8).

        With ``yields`` (training items per answered item, per type; 1 where missing), the score
        is per asked item: a type whose one item labels many (descriptions: one per cluster its
        segment covers) removes that much more of its uncertainty (diagnosis.md, H9).

        With ``progress`` (each type's ``UncertaintyProgress`` factor; 1 where missing), the score is
        also times how far the type's uncertainty fell while it was asked.
        """
        self.last = self._decide(uncertainties, available, gates, asked or {}, yields or {}, progress or {})
        return None if self.last is None else self.last.chosen

    def _decide(
        self,
        uncertainties: Mapping[FeedbackType, float] | None,
        available: Collection[FeedbackType] | None,
        gates: Mapping[FeedbackType, float] | None,
        asked: Mapping[FeedbackType, int],
        yields: Mapping[FeedbackType, float],
        progress: Mapping[FeedbackType, float],
    ) -> TypeDecision | None:
        types = self.types if available is None else tuple(t for t in self.types if t in available)
        if not types:
            return None
        given = {t: float(uncertainties.get(t, float("inf"))) for t in types} if uncertainties is not None else {}
        if self.strategy is TypeChoice.ROUND_ROBIN:
            chosen = types[self._turn % len(types)]
            self._turn += 1
            return TypeDecision(chosen, self.strategy, "in turn", given)
        if self.strategy is TypeChoice.RANDOM:
            return TypeDecision(types[int(self._rng.integers(len(types)))], self.strategy, "drawn", given)
        if self.strategy is TypeChoice.MIX:
            weights = np.array([self.weights[self.types.index(t)] for t in types])
            if weights.sum() <= 0:
                return None
            probabilities = weights / weights.sum()
            chosen = types[int(self._rng.choice(len(types), p=probabilities))]
            drawn = dict(zip(types, probabilities.tolist(), strict=True))
            return TypeDecision(chosen, self.strategy, "drawn", given, drawn)
        if uncertainties is None:
            raise ValueError("the uncertainty strategy needs the types' uncertainties")
        gate = {t: 1.0 if gates is None else max(float(gates.get(t, 1.0)), GATE_FLOOR) for t in types}
        factors = {t: gate[t] * float(yields.get(t, 1.0)) * float(progress.get(t, 1.0)) / self.costs[t] for t in types}
        untrained = [t for t in types if not np.isfinite(given[t])]
        if untrained:  # a type with no model yet: ask it first, in turn
            chosen = untrained[self._turn % len(untrained)]
            self._turn += 1
            return TypeDecision(chosen, self.strategy, "untrained first", given, factors)
        total = sum(asked.get(t, 0) for t in types)
        below = [t for t in types if total and asked.get(t, 0) < self.floor * total]
        if below:
            chosen = min(below, key=lambda t: asked.get(t, 0))
            return TypeDecision(chosen, self.strategy, "below its floor", given, factors)
        scores = {t: given[t] * factors[t] for t in types}
        chosen = max(types, key=scores.__getitem__)
        measured = {t: float(progress[t]) for t in types if t in progress}
        return TypeDecision(chosen, self.strategy, "highest score", given, factors, scores, measured)


def select_items(
    feedback_type: FeedbackType,
    candidates: Sequence[RecordedSegment],
    n: int,
    strategy: SegmentChoice,
    joint_reward: JointReward,
    rng: np.random.Generator,
    oversample: int = 10,
    cache: PredictionCache | None = None,
) -> list[tuple[RecordedSegment, ...]]:
    """``n`` items for a query of ``feedback_type``: single segments or pairs (fewer if the pool is
    short). Disagreement falls back to random while the type has no model."""
    # Plain strings equal the enum members but are not them: the "is" tests below would misroute them.
    feedback_type, strategy = FeedbackType(feedback_type), SegmentChoice(strategy)
    per_item = KINDS[feedback_type].segments_per_item
    if len(candidates) < per_item:
        return []
    pool_size = min(len(candidates), n * per_item * (oversample if strategy is SegmentChoice.DISAGREEMENT else 1))
    picked = [candidates[i] for i in rng.choice(len(candidates), size=pool_size, replace=False)]
    if per_item == 1:
        items: list[tuple[RecordedSegment, ...]] = [(s,) for s in picked]
    else:
        order = rng.permutation(len(picked))
        items = [(picked[a], picked[b]) for a, b in zip(order[0::2], order[1::2], strict=False)]
    if strategy is SegmentChoice.RANDOM or len(items) <= n:
        return items[:n]
    scored = _score_with_one_model(joint_reward, picked, cache or PredictionCache())
    if scored is None or feedback_type not in scored[0].trained:
        return items[:n]
    snapshot, _, (all_returns, _) = scored
    returns = all_returns[snapshot.trained.index(feedback_type)]  # (M, N)
    index = {id(s): i for i, s in enumerate(picked)}
    if per_item == 1:
        scores = np.array([returns[:, index[id(s)]].std() for (s,) in items])
    else:
        first = np.array([index[id(a)] for a, _ in items])
        second = np.array([index[id(b)] for _, b in items])
        # the logistic function as tanh: 1 / (1 + exp(-x)) overflows (and warns) once returns differ by ~710
        probability = 0.5 + 0.5 * np.tanh(0.5 * (returns[:, first] - returns[:, second]))
        scores = probability.std(axis=0)
    return [items[i] for i in np.argsort(-scores)[:n]]


def build_query(
    query_id: str, env_id: str, feedback_type: FeedbackType, items: Sequence[tuple[RecordedSegment, ...]]
) -> Query:
    """The protocol query of ``feedback_type`` about ``items``."""
    feedback_type = FeedbackType(feedback_type)  # "rating" is not FeedbackType.RATING
    if feedback_type is FeedbackType.RATING:
        return RatingQuery(query_id, env_id, segments=tuple(s.segment for (s,) in items))
    if feedback_type is FeedbackType.COMPARISON:
        return ComparisonQuery(query_id, env_id, pairs=tuple((a.segment, b.segment) for a, b in items))
    if feedback_type is FeedbackType.DEMONSTRATION:
        horizon = max(len(s.segment) for (s,) in items)
        return DemonstrationQuery(query_id, env_id, starts=tuple(s.segment.start for (s,) in items), horizon=horizon)
    if feedback_type is FeedbackType.CORRECTION:
        return CorrectionQuery(query_id, env_id, segments=tuple(s.segment for (s,) in items))
    if feedback_type is FeedbackType.DESCRIPTION:
        return DescriptionQuery(query_id, env_id, segments=tuple(s.segment for (s,) in items))
    return DescriptivePreferenceQuery(query_id, env_id, pairs=tuple((a.segment, b.segment) for a, b in items))
