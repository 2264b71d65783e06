"""The oracle: a simulated teacher answering the six feedback types from the ground-truth world.

Plain logic, no network: ``Oracle.answer(query)`` returns a reply or raises ``AnswerError`` with
the error code an error reply carries. The Zenoh service (``network.answerer``) wraps it. The world
(``ground_truth.world.World``) replays, rolls out and clusters; the oracle adds the teacher's noise
model and the rating bins, which follow the returns it is asked about.
"""

from __future__ import annotations

import logging
import threading
import zipfile
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from common.files import quarantine, save_npz
from ground_truth.calibration import ReturnWindow
from ground_truth.world import World
from oracle_server.config import DescriptivePreferenceVariant, OracleConfig
from oracle_server.teacher import ComparedValues, Teacher
from protocol import (
    ComparisonQuery,
    ComparisonReply,
    Correction,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    Description,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreference,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    ErrorCode,
    FeedbackType,
    Preference,
    Query,
    RatingQuery,
    RatingReply,
    Reply,
    Segment,
)
from protocol.errors import AnswerError
from protocol.kinds import KINDS, QUERY_TYPES, Asked, asked_items
from simulation.simulators import Rollout

log = logging.getLogger(__name__)


RATING_WINDOW_FILE = "rating_window.npz"


class Oracle:
    """Answers feedback queries for one environment as the paper's simulated teacher.

    Build it with ``Oracle.create``; ``close`` persists its online state and closes its world.

    Args:
        config: the oracle's configuration.
        world: the environment's ground truth (simulation workers, calibration, clusters).
        answerer_id: written into every reply.
    """

    def __init__(self, config: OracleConfig, world: World, answerer_id: str) -> None:
        self.config = config
        self.world = world
        self.answerer_id = answerer_id
        calibration = world.calibration
        self.teacher = Teacher(config.teacher, gamma=calibration.gamma)
        self.window = ReturnWindow(
            calibration.segment_values(self.teacher.segment_value), config.rating_window, self.teacher.skip_threshold
        )
        self.compared = ComparedValues(config.teacher.tie_window) if config.teacher.tie_window else None
        """The scale of "equal" comparisons when it follows the segments compared (``tie_window``)."""
        self._window_path = config.world.env_state_dir / RATING_WINDOW_FILE
        if world.fresh_calibration:  # a window kept on top of another calibration set is stale
            self._window_path.unlink(missing_ok=True)
        elif self._window_path.is_file():
            self._restore_window()
        info = world.info
        # Demonstration noise scales and bounds come from the calibration steps.
        self._obs_std = calibration.observations.std(axis=0)
        self._obs_bounds = (calibration.observations.min(axis=0), calibration.observations.max(axis=0))
        self._act_std = None if info.discrete else calibration.actions.std(axis=0)
        self._act_bounds: tuple[np.ndarray, np.ndarray] | None = None
        if info.action_low is not None and info.action_high is not None:
            self._act_bounds = (info.action_low, info.action_high)
        self.counts: Counter[str] = Counter()
        self._counts_lock = threading.Lock()

    @classmethod
    def create(cls, config: OracleConfig, answerer_id: str, *, progress: Callable[[str], None] = log.info) -> Oracle:
        """Build the world (workers, calibration set, clusters), then the oracle on it."""
        world = World.create(config.world, progress=progress)
        try:
            return cls(config, world, answerer_id)
        except BaseException:
            world.close()
            raise

    # --- answering ------------------------------------------------------------------------------

    def answer(self, query: Query) -> Reply:
        """Answer one query.

        Raises:
            AnswerError: wrong environment, a segment that does not replay, no expert.
        """
        self.world.check_environment(query)
        if query.feedback_type not in self.config.feedback_types:
            raise AnswerError(
                ErrorCode.UNSUPPORTED_TYPE,
                f"this oracle answers {', '.join(t.value for t in self.config.feedback_types)} (--types); "
                f"send {query.feedback_type.value} queries to another answerer",
            )
        handler = HANDLERS.get(query.feedback_type)
        if handler is None or not isinstance(query, QUERY_TYPES[query.feedback_type]):
            raise AnswerError(ErrorCode.UNSUPPORTED_TYPE, f"not a query: {type(query).__name__}")
        cost = simulated_steps(query, len(self.world.info.expert_names))
        if cost > self.config.max_query_steps:
            raise AnswerError(
                ErrorCode.QUERY_TOO_COSTLY,
                f"this query would simulate {cost:,} steps (items x steps x policies); this oracle's cap is "
                f"{self.config.max_query_steps:,} (--max-query-steps): split it into smaller queries",
            )
        reply = handler(self, query)  # an ItemError is an AnswerError: its message names the item
        with self._counts_lock:
            self.counts[query.feedback_type.value] += 1
        return reply

    @property
    def env_id(self) -> str:
        return self.world.env_id

    @property
    def feedback_types(self) -> tuple[FeedbackType, ...]:
        """The types it answers: those configured, less demonstrations and corrections without experts."""
        return self.world.servable(self.config.feedback_types)

    def _rating(self, query: RatingQuery) -> RatingReply:
        rewards = self.world.replay(query.segments)
        values = [self.teacher.segment_value(r) for r in rewards]
        bins, rng = self.window.bins(), self.teacher.rng(query.query_id)
        ratings = [
            None if self.teacher.skip(v, bins.skip_threshold) else self.teacher.rating(bins.rating(v), rng)
            for v in values
        ]
        self.observe(query.segments, rewards, values)
        return RatingReply(query_id=query.query_id, answerer=self.answerer_id, ratings=tuple(ratings))

    def _comparison(self, query: ComparisonQuery) -> ComparisonReply:
        segments = [s for pair in query.pairs for s in pair]
        rewards = self.world.replay_pairs(segments)
        values = np.array([self.teacher.segment_value(r) for r in rewards])
        listed = values.tolist()
        bins, rng = self.window.bins(), self.teacher.rng(query.query_id)
        scale = bins.std if self.compared is None else self.compared.scale(listed, bins.low, bins.high)
        preferences = self._prefer_pairs(
            values, self.teacher.perturb(values, bins.low, bins.high, rng), scale, bins.skip_threshold, rng
        )
        kept = self.observe(segments, rewards, listed)
        if self.compared is not None:
            self.compared.add([v for v, k in zip(listed, kept, strict=True) if k])
        return ComparisonReply(query_id=query.query_id, answerer=self.answerer_id, preferences=preferences)

    def _demonstration(self, query: DemonstrationQuery) -> DemonstrationReply:
        self.world.require_experts(FeedbackType.DEMONSTRATION)
        horizons = [query.horizon] * len(query.starts)
        rollouts = self.world.best_expert_rollouts(query.starts, horizons)()
        rng = self.teacher.rng(query.query_id)
        rollouts = self._with_mistakes(rollouts, query.horizon, rng)
        demonstrations = tuple(self._noisy_segment(r, rng) for r in rollouts)
        return DemonstrationReply(query_id=query.query_id, answerer=self.answerer_id, demonstrations=demonstrations)

    def _correction(self, query: CorrectionQuery) -> CorrectionReply:
        self.world.require_experts(FeedbackType.CORRECTION)
        lengths = [len(s) for s in query.segments]
        # Replay (which also validates the segments) and expert rollouts run side by side.
        replayed = self.world.start_replay(query.segments)
        starts = [s.start for s in query.segments]
        rollouts = self.world.best_expert_rollouts(starts, lengths)
        rewards = replayed()  # first: a segment that does not replay is the more precise error
        candidates = rollouts()
        rng = self.teacher.rng(query.query_id)
        bins = self.window.bins()
        original = np.array([self.teacher.segment_value(r) for r in rewards])
        corrected = np.array([self.teacher.segment_value(r.rewards) for r in candidates])
        noisy = self.teacher.perturb(np.concatenate([original, corrected]), bins.low, bins.high, rng)
        noisy_original, noisy_corrected = noisy[: len(original)], noisy[len(original) :]
        mistaken = [self.teacher.mistake(rng) for _ in candidates]
        if any(mistaken):
            randoms = self.world.random_rollouts(starts, max(lengths), int(rng.integers(2**31)))
        corrections = []
        for i, candidate in enumerate(candidates):
            if mistaken[i]:
                corrections.append(Correction(segment=randoms[i].truncated(lengths[i]).to_segment()))
            elif self.teacher.improves(noisy_corrected[i], noisy_original[i], bins.std):
                corrections.append(Correction(segment=candidate.to_segment()))
            else:
                corrections.append(Correction(segment=None))
        self.observe(query.segments, rewards, original.tolist())
        return CorrectionReply(query_id=query.query_id, answerer=self.answerer_id, corrections=tuple(corrections))

    def _description(self, query: DescriptionQuery) -> DescriptionReply:
        rewards = self.world.replay(query.segments)
        rng = self.teacher.rng(query.query_id)
        describe, threshold, _ = self._describer(rng)
        descriptions = [describe(s) for s in query.segments]
        items = tuple(None if self.teacher.skip(d.reward, threshold) else d for d in descriptions)
        self.observe(query.segments, rewards, None)
        return DescriptionReply(query_id=query.query_id, answerer=self.answerer_id, descriptions=items)

    def _descriptive_preference(self, query: DescriptivePreferenceQuery) -> DescriptivePreferenceReply:
        segments = [s for pair in query.pairs for s in pair]
        rewards = self.world.replay_pairs(segments)
        rng = self.teacher.rng(query.query_id)
        describe, threshold, scale = self._describer(rng)
        descriptions = [describe(s) for s in segments]
        clusters: list[int | None] = [None] * len(descriptions)
        if self.config.descriptive_preference is DescriptivePreferenceVariant.SAMPLED_CLUSTERS:
            clusters = list(sample_clusters(descriptions, rng))
        values = np.array([d.judged_reward(c) for d, c in zip(descriptions, clusters, strict=True)])
        # Values are already noisy (per cluster, in describe): no second perturbation here.
        preferences = self._prefer_pairs(values, values, scale, threshold, rng)
        sides = zip(descriptions[::2], descriptions[1::2], clusters[::2], clusters[1::2], strict=True)
        items = tuple(
            None if p is None else DescriptivePreference(p, first, second, first_cluster, second_cluster)
            for p, (first, second, first_cluster, second_cluster) in zip(preferences, sides, strict=True)
        )
        self.observe(segments, rewards, None)
        return DescriptivePreferenceReply(query_id=query.query_id, answerer=self.answerer_id, preferences=items)

    # --- parts ----------------------------------------------------------------------------------

    def _prefer_pairs(
        self, values: np.ndarray, noisy: np.ndarray, scale: float, threshold: float | None, rng: np.random.Generator
    ) -> tuple[Preference | None, ...]:
        """Preferences over consecutive pairs of values; skipped where both are below the threshold."""
        preferences: list[Preference | None] = []
        for i in range(0, len(values), 2):
            if self.teacher.skip(max(values[i], values[i + 1]), threshold):
                preferences.append(None)
            else:
                preferences.append(self.teacher.prefer(noisy[i], noisy[i + 1], scale, rng))
        return tuple(preferences)

    def _describer(self, rng: np.random.Generator) -> tuple[Callable[[Segment], Description], float | None, float]:
        """A function describing a segment's pairs under one cluster model, with the cluster rewards
        of that model perturbed once for the whole query; the skip threshold on those rewards; and
        their std (the scale of "equal" region comparisons), all from the same model."""
        model = self.world.cluster_model
        true_rewards = model.mean_rewards()
        populated = true_rewards[model.counts > 0]
        low, high = self.world.cluster_reward_range(model)
        perturbed: dict[int, float] = {}

        def judged(i: int) -> float:
            if i not in perturbed:
                if self.teacher.mistake(rng):
                    perturbed[i] = float(rng.uniform(low, high))
                else:
                    perturbed[i] = float(self.teacher.perturb(np.array([true_rewards[i]]), low, high, rng)[0])
            return perturbed[i]

        def describe(segment: Segment) -> Description:
            assignments = self.world.assign(segment, model)
            ids = np.unique(assignments)
            return self.world.description(model, assignments, np.array([judged(int(i)) for i in ids]))

        return describe, self.teacher.skip_threshold(populated), float(true_rewards.std())

    def observe(
        self, segments: Sequence[Segment], rewards: Sequence[np.ndarray], values: list[float] | None
    ) -> list[bool]:
        """Let the rating bins (``values``: the teacher's value of each segment) and the world's
        k-means buffer follow the segments the oracle was asked about: the plausible ones only, so
        that no asker's segment can move what every other asker is answered from. Returns which
        segments were kept."""
        keep = self.world.plausible(segments, rewards)
        if values is not None:
            self.window.add([v for v, k in zip(values, keep, strict=True) if k])
        self.world.observe([s for s, k in zip(segments, keep, strict=True) if k],
                           [r for r, k in zip(rewards, keep, strict=True) if k])  # fmt: skip
        return list(keep)

    def _with_mistakes(self, rollouts: list[Rollout], horizon: int, rng: np.random.Generator) -> list[Rollout]:
        mistaken = [self.teacher.mistake(rng) for _ in rollouts]
        if not any(mistaken):
            return rollouts
        randoms = self.world.random_rollouts([r.start for r in rollouts], horizon, int(rng.integers(2**31)))
        return [random if m else r for r, random, m in zip(rollouts, randoms, mistaken, strict=True)]

    def _noisy_segment(self, rollout: Rollout, rng: np.random.Generator) -> Segment:
        observations, actions = self.teacher.perturb_demonstration(
            rollout.observations, rollout.actions, self._obs_std, self._obs_bounds, self._act_std, self._act_bounds, rng
        )
        return Segment(observations=observations, actions=actions, start=rollout.start)

    # --- state ----------------------------------------------------------------------------------

    def status(self) -> dict[str, object]:
        """Numbers for the status key."""
        bins, values = self.window.bins(), self.window.values()
        with self._counts_lock:
            counts = dict(self.counts)
        return {
            **self.world.status(),
            "rating_window": len(values),
            "rating_online_returns": self.window.online_count,
            "rating_edges": [float(e) for e in bins.edges],
            "rating_window_extremes": [float(v) for v in (values.min(), values.max())],
            "rating_std": bins.std,
            "equal_fraction": self.config.teacher.equal_fraction,
            "tie_window": self.config.teacher.tie_window,
            "tie_scale": None if self.compared is None else self.compared.scale([], bins.low, bins.high),
            "max_query_steps": self.config.max_query_steps,
            "descriptive_preference": self.config.descriptive_preference.value,
            "beta": self.config.teacher.beta,
            "teacher_seed": self.config.teacher.seed,
            "answered": counts,
        }

    def save(self, *, wait: bool = True) -> None:
        """Persist the rating window and the world's clusters (``wait=False``: skip the clusters if
        they are being updated, so a periodic save never stalls the caller behind a re-fit)."""
        self._save_window()
        self.world.save(wait=wait)

    def close(self) -> None:
        """Persist the rating window, then close the world (its clusters persist, its workers stop)."""
        self._save_window()
        self.world.close()

    def _save_window(self) -> None:
        low, high = self.window.range
        compared = np.zeros(0) if self.compared is None else self.compared.values()
        save_npz(self._window_path, returns=self.window.values(), online_count=self.window.online_count,
                 low=low, high=high, compared=compared)  # fmt: skip

    def _restore_window(self) -> None:
        """Resume the persisted rating window, or quarantine it (logged) when it fails validation."""
        try:
            with np.load(self._window_path, allow_pickle=False) as data:
                returns, count = data["returns"], int(data["online_count"])
                low = float(data["low"]) if "low" in data else float(returns.min())  # saved before the range was
                high = float(data["high"]) if "high" in data else float(returns.max())
                compared = data.get("compared")  # empty without a tie window; absent in older files
            if self.compared is not None and compared is not None:
                self.compared.restore(compared, self.world.plausibility.largest_return)
            self.window.restore_online(returns, count, low, high, self.world.plausibility.largest_return)
        except (
            OSError,
            ValueError,
            KeyError,
            EOFError,
            zipfile.BadZipFile,
        ) as error:  # InvalidWindowState: a ValueError
            quarantine(self._window_path, f"{type(error).__name__}: {error}")


def sample_clusters(descriptions: Sequence[Description], rng: np.random.Generator) -> tuple[int, ...]:
    """One cluster id of each description, uniformly among its clusters: the paper samples clusters,
    not steps, so a cluster the segment passes once counts as much as one it stays in."""
    return tuple(int(d.cluster_ids[rng.integers(len(d.cluster_ids))]) for d in descriptions)


def simulated_steps(query: Query, n_experts: int) -> int:
    """What answering ``query`` costs in simulated steps, known before any work: the steps asked
    about (segments, both segments of pairs, or starts x horizon) times the policies run on them
    (the replay; for demonstrations every expert and random behaviour instead; corrections both)."""
    kind = KINDS[query.feedback_type]
    items = asked_items(query)
    if kind.asked is Asked.START:
        steps = len(items) * cast(DemonstrationQuery, query).horizon
    elif kind.asked is Asked.PAIR:
        steps = sum(len(a) + len(b) for a, b in cast(Sequence[tuple[Segment, Segment]], items))
    else:
        steps = sum(len(segment) for segment in cast(Sequence[Segment], items))
    if not kind.acting:
        return steps
    return steps * (n_experts + 1 + (kind.asked is not Asked.START))


HANDLERS: dict[FeedbackType, Callable[[Oracle, Any], Reply]] = {
    FeedbackType.RATING: Oracle._rating,
    FeedbackType.COMPARISON: Oracle._comparison,
    FeedbackType.DEMONSTRATION: Oracle._demonstration,
    FeedbackType.CORRECTION: Oracle._correction,
    FeedbackType.DESCRIPTION: Oracle._description,
    FeedbackType.DESCRIPTIVE_PREFERENCE: Oracle._descriptive_preference,
}
"""How the simulated teacher answers each feedback type (the paper's definitions, section 3 and appendix D)."""
