"""The oracle: answers the six feedback types from its own simulator, experts and calibration.

Plain logic, no network: ``Oracle.answer(query)`` returns a reply or raises ``OracleError`` with
the error code an error reply carries. The Zenoh service (``oracle_server.service``) wraps it.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from oracle_server.calibration import CalibrationSet, RatingBins, ReturnWindow, build_calibration_set
from oracle_server.clusters import ClusterModel, StateActionClusters
from oracle_server.config import OracleConfig
from oracle_server.experts import ExpertFiles
from oracle_server.ground_truth import GroundTruthPool, ItemError
from oracle_server.simulator import Rollout
from oracle_server.teacher import Teacher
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
    SimState,
)

log = logging.getLogger(__name__)


class OracleError(Exception):
    """A query the oracle answers with an error reply."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code, self.message = code, message


class Oracle:
    """Answers feedback queries for one environment.

    Build it with ``Oracle.create``; ``close`` persists its online state.

    Args:
        config: the oracle's configuration.
        pool: simulators and experts (worker processes).
        calibration: the calibration set.
        answerer_id: written into every reply.
    """

    def __init__(
        self, config: OracleConfig, pool: GroundTruthPool, calibration: CalibrationSet, answerer_id: str
    ) -> None:
        self.config = config
        self.pool = pool
        self.info = pool.info
        self.calibration = calibration
        self.answerer_id = answerer_id
        self.teacher = Teacher(config.teacher, gamma=calibration.gamma)
        state_dir = config.env_state_dir
        self.window = ReturnWindow(
            calibration.segment_values(self.teacher.segment_value), config.rating_window, self.teacher.skip_threshold
        )
        self._window_path = state_dir / "rating_window.npz"
        if self._window_path.is_file():
            with np.load(self._window_path, allow_pickle=False) as data:
                self.window.restore_online(data["returns"], int(data["online_count"]))
        self.clusters = StateActionClusters(
            calibration.observations,
            calibration.actions,
            calibration.rewards,
            n_clusters=config.n_clusters,
            buffer_size=config.cluster_buffer,
            refit_every=config.refit_every,
            seed=config.seed,
            path=state_dir / "clusters.npz",
        )
        self.clusters.start()
        if not self.info.expert_names:
            log.warning(
                "no experts for %s: demonstrations and corrections will answer no_expert_available "
                "(pass --expert-dir; oracle-demo trains one into demo_experts/)",
                config.env_id,
            )
        # Demonstration noise scales and bounds come from the calibration steps.
        self._obs_std = calibration.observations.std(axis=0)
        self._obs_bounds = (calibration.observations.min(axis=0), calibration.observations.max(axis=0))
        continuous = not self.info.discrete
        self._act_std = calibration.actions.std(axis=0) if continuous else None
        self._act_bounds: tuple[np.ndarray, np.ndarray] | None = None
        if self.info.action_low is not None and self.info.action_high is not None:
            self._act_bounds = (self.info.action_low, self.info.action_high)
        self.counts: Counter[str] = Counter()
        self._counts_lock = threading.Lock()
        self._handlers: dict[type, Callable[[Any], Reply]] = {
            RatingQuery: self._rating,
            ComparisonQuery: self._comparison,
            DemonstrationQuery: self._demonstration,
            CorrectionQuery: self._correction,
            DescriptionQuery: self._description,
            DescriptivePreferenceQuery: self._descriptive_preference,
        }

    @classmethod
    def create(cls, config: OracleConfig, answerer_id: str, *, progress: Callable[[str], None] = log.info) -> Oracle:
        """Start the workers, load or build the calibration set, and make the oracle."""
        files = ExpertFiles.find(config.expert_dir, config.env_id)
        pool = GroundTruthPool(
            config.env_id,
            files.experts,
            files.checkpoints,
            n_workers=config.n_workers,
            rtol=config.replay_rtol,
            atol=config.replay_atol,
        )
        try:
            calibration = load_or_build_calibration(config, pool, files, progress)
            oracle = cls(config, pool, calibration, answerer_id)
        except BaseException:
            pool.close()
            raise
        if config.blas_threads is not None:
            ThreadpoolController().limit(limits=config.blas_threads)  # process-wide, from now on
        return oracle

    # --- answering ------------------------------------------------------------------------------

    def answer(self, query: Query) -> Reply:
        """Answer one query.

        Raises:
            OracleError: wrong environment, a segment that does not replay, no expert.
        """
        self.check_environment(query)
        if query.feedback_type not in self.config.feedback_types:
            raise OracleError(
                ErrorCode.UNSUPPORTED_TYPE,
                f"this oracle answers {', '.join(t.value for t in self.config.feedback_types)} (--types); "
                f"send {query.feedback_type.value} queries to another answerer",
            )
        handler = self._handlers.get(type(query))
        if handler is None:
            raise OracleError(ErrorCode.UNSUPPORTED_TYPE, f"not a query: {type(query).__name__}")
        try:
            reply = handler(query)
        except ItemError as error:
            raise OracleError(error.code, str(error)) from None
        with self._counts_lock:
            self.counts[query.feedback_type.value] += 1
        return reply

    @property
    def env_id(self) -> str:
        return self.config.env_id

    def check_environment(self, query: Query) -> None:
        """Raise ``OracleError`` (``wrong_environment``) for a query about another environment."""
        if query.env_id != self.config.env_id:
            raise OracleError(
                ErrorCode.WRONG_ENVIRONMENT,
                f"this oracle answers for {self.config.env_id!r}, the query is about {query.env_id!r}",
            )

    @property
    def feedback_types(self) -> tuple[FeedbackType, ...]:
        """The types it answers: those configured, less demonstrations and corrections without experts."""
        needs_experts = (FeedbackType.DEMONSTRATION, FeedbackType.CORRECTION)
        return tuple(t for t in self.config.feedback_types if t not in needs_experts or self.info.expert_names)

    def _rating(self, query: RatingQuery) -> RatingReply:
        rewards = self.pool.replay_segments(query.segments)()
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
        rewards = self.replay_pairs(segments)
        values = np.array([self.teacher.segment_value(r) for r in rewards])
        bins, rng = self.window.bins(), self.teacher.rng(query.query_id)
        preferences = self._prefer_pairs(
            values, self.teacher.perturb(values, bins.low, bins.high, rng), bins.std, bins.skip_threshold, rng
        )
        self.observe(segments, rewards, values.tolist())
        return ComparisonReply(query_id=query.query_id, answerer=self.answerer_id, preferences=preferences)

    def _demonstration(self, query: DemonstrationQuery) -> DemonstrationReply:
        self.require_experts(FeedbackType.DEMONSTRATION)
        horizons = [query.horizon] * len(query.starts)
        rollouts = self.pool.best_expert_rollouts(query.starts, horizons, self.calibration.gamma)()
        rng = self.teacher.rng(query.query_id)
        rollouts = self._with_mistakes(rollouts, query.horizon, rng)
        demonstrations = tuple(self._noisy_segment(r, rng) for r in rollouts)
        return DemonstrationReply(query_id=query.query_id, answerer=self.answerer_id, demonstrations=demonstrations)

    def _correction(self, query: CorrectionQuery) -> CorrectionReply:
        self.require_experts(FeedbackType.CORRECTION)
        lengths = [len(s) for s in query.segments]
        # Replay (which also validates the segments) and expert rollouts run side by side.
        replayed = self.pool.replay_segments(query.segments)
        starts = [s.start for s in query.segments]
        rollouts = self.pool.best_expert_rollouts(starts, lengths, self.calibration.gamma)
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
            randoms = self.pool.random_rollouts(starts, max(lengths), int(rng.integers(2**31)))
        corrections = []
        for i, candidate in enumerate(candidates):
            if mistaken[i]:
                corrections.append(Correction(segment=randoms[i].truncated(lengths[i]).to_segment()))
            elif noisy_corrected[i] > noisy_original[i]:
                corrections.append(Correction(segment=candidate.to_segment()))
            else:
                corrections.append(Correction(segment=None))
        self.observe(query.segments, rewards, original.tolist())
        return CorrectionReply(query_id=query.query_id, answerer=self.answerer_id, corrections=tuple(corrections))

    def _description(self, query: DescriptionQuery) -> DescriptionReply:
        rewards = self.pool.replay_segments(query.segments)()
        rng = self.teacher.rng(query.query_id)
        describe, threshold, _ = self._describer(rng)
        descriptions = [describe(s) for s in query.segments]
        items = tuple(None if self.teacher.skip(d.reward, threshold) else d for d in descriptions)
        self.observe(query.segments, rewards, None)
        return DescriptionReply(query_id=query.query_id, answerer=self.answerer_id, descriptions=items)

    def _descriptive_preference(self, query: DescriptivePreferenceQuery) -> DescriptivePreferenceReply:
        segments = [s for pair in query.pairs for s in pair]
        rewards = self.replay_pairs(segments)
        rng = self.teacher.rng(query.query_id)
        describe, threshold, scale = self._describer(rng)
        descriptions = [describe(s) for s in segments]
        values = np.array([d.reward for d in descriptions])
        # Values are already noisy (per cluster, in describe): no second perturbation here.
        preferences = self._prefer_pairs(values, values, scale, threshold, rng)
        items = tuple(
            None if p is None else DescriptivePreference(p, descriptions[2 * i], descriptions[2 * i + 1])
            for i, p in enumerate(preferences)
        )
        self.observe(segments, rewards, None)
        return DescriptivePreferenceReply(query_id=query.query_id, answerer=self.answerer_id, preferences=items)

    # --- parts ----------------------------------------------------------------------------------

    def replay_pairs(self, segments: list[Segment]) -> list[np.ndarray]:
        """Replay the flattened segments of pairs; errors name the pair and which of its segments."""
        try:
            return self.pool.replay_segments(segments)()
        except ItemError as error:
            side = "first" if error.index % 2 == 0 else "second"
            raise ItemError(error.index // 2, f"{side} segment: {error.message}", error.code) from None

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
        model = self.clusters.model
        true_rewards = model.mean_rewards()
        populated = true_rewards[model.counts > 0]
        low, high = self.cluster_reward_range(model)
        perturbed: dict[int, float] = {}

        def judged(i: int) -> float:
            if i not in perturbed:
                if self.teacher.mistake(rng):
                    perturbed[i] = float(rng.uniform(low, high))
                else:
                    perturbed[i] = float(self.teacher.perturb(np.array([true_rewards[i]]), low, high, rng)[0])
            return perturbed[i]

        def describe(segment: Segment) -> Description:
            assignments = self.clusters.assign(segment.observations, segment.actions, model)
            ids = np.unique(assignments)
            return self.description(model, assignments, np.array([judged(int(i)) for i in ids]))

        return describe, self.teacher.skip_threshold(populated), float(true_rewards.std())

    def description(self, model: ClusterModel, assignments: np.ndarray, rewards: np.ndarray) -> Description:
        """The ``Description`` of pairs with these cluster ``assignments`` under ``model``, the
        clusters (ascending ids) judged ``rewards`` (by the teacher here, by people elsewhere)."""
        ids = np.unique(assignments)
        counts = np.maximum(model.counts[ids], 1)[:, None]
        return Description(
            assignments=assignments,
            cluster_ids=ids,
            mean_observations=(model.sums_obs[ids] / counts).reshape(len(ids), *self.info.obs_shape),
            mean_actions=(model.sums_act[ids] / counts).reshape(len(ids), *self.info.action_shape),
            rewards=np.asarray(rewards, dtype=np.float64),
            sizes=model.counts[ids].astype(np.int64),
        )

    def cluster_reward_range(self, model: ClusterModel) -> tuple[float, float]:
        """Lowest and highest mean reward of the populated clusters of ``model`` (the range judged
        cluster rewards are bounded to)."""
        populated = model.mean_rewards()[model.counts > 0]
        return float(populated.min()), float(populated.max())

    def rollouts(self, starts: Sequence[SimState], horizon: int, *, seed: int) -> list[list[Rollout]]:
        """Per start state: every expert's rollout, then one of random behaviour (for people to
        choose from; ``ItemError`` for a start that does not restore)."""
        experts = range(len(self.info.expert_names))
        futures = [self.pool.submit("expert_rollouts", e, list(starts), horizon) for e in experts]
        futures.append(self.pool.submit("random_rollouts", list(starts), horizon, seed))
        per_policy = [future.result() for future in futures]
        return [[rollouts[i] for rollouts in per_policy] for i in range(len(starts))]

    def observe(self, segments: Sequence[Segment], rewards: Sequence[np.ndarray], values: list[float] | None) -> None:
        """Let the rating bins and the k-means buffer follow the segments the oracle was asked about."""
        if values is not None:
            self.window.add(values)
        observations = np.concatenate([s.observations for s in segments]).astype(np.float64)
        actions = np.concatenate([s.actions for s in segments])
        self.clusters.add(observations, actions, np.concatenate(rewards))

    def require_experts(self, feedback_type: FeedbackType) -> None:
        if not self.info.expert_names:
            where = (
                f"no *.zip or *.policy.npz expert in {self.config.expert_dir / self.config.env_id}"
                if self.config.expert_dir
                else "it was started with --no-experts"
            )
            raise OracleError(
                ErrorCode.NO_EXPERT_AVAILABLE,
                f"{feedback_type.value} needs expert policies and none are loaded for {self.config.env_id}: "
                f"{where}. Train them (oracle-train-experts; oracle-demo trains a small one) or pass --expert-dir.",
            )

    def _with_mistakes(self, rollouts: list[Rollout], horizon: int, rng: np.random.Generator) -> list[Rollout]:
        mistaken = [self.teacher.mistake(rng) for _ in rollouts]
        if not any(mistaken):
            return rollouts
        randoms = self.pool.random_rollouts([r.start for r in rollouts], horizon, int(rng.integers(2**31)))
        return [random if m else r for r, random, m in zip(rollouts, randoms, mistaken, strict=True)]

    def _noisy_segment(self, rollout: Rollout, rng: np.random.Generator) -> Segment:
        observations, actions = self.teacher.perturb_demonstration(
            rollout.observations, rollout.actions, self._obs_std, self._obs_bounds, self._act_std, self._act_bounds, rng
        )
        return Segment(observations=observations, actions=actions, start=rollout.start)

    # --- state ----------------------------------------------------------------------------------

    def rating_bins(self) -> RatingBins:
        return self.window.bins()

    def status(self) -> dict[str, object]:
        """Numbers for the status key."""
        bins = self.window.bins()
        with self._counts_lock:
            counts = dict(self.counts)
        return {
            "calibration_segments": len(self.calibration),
            "calibration_steps": len(self.calibration.rewards),
            "calibration_sources": len(self.calibration.sources),
            "gamma": self.calibration.gamma,
            "rating_window": len(self.window.values()),
            "rating_online_returns": self.window.online_count,
            "rating_edges": [float(e) for e in bins.edges],
            "clusters": self.clusters.model.n_clusters,
            "cluster_buffer": self.clusters.buffered,
            "cluster_version": self.clusters.model.version,
            "cluster_refits": self.clusters.refits,
            "experts": list(self.info.expert_names),
            "expert_algorithms": list(self.info.expert_algorithms),
            "workers": self.pool.n_workers,
            "beta": self.config.teacher.beta,
            "teacher_seed": self.config.teacher.seed,
            "answered": counts,
        }

    def save(self, *, wait: bool = True) -> None:
        """Persist the rating window and the clusters (``wait=False``: skip the clusters if they are
        being updated, so a periodic save never stalls the caller behind a re-fit)."""
        path = self._window_path
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, returns=self.window.values(), online_count=self.window.online_count)
        tmp.replace(path)
        self.clusters.save(wait=wait)

    def close(self) -> None:
        """Stop the cluster thread, persist, and stop the workers."""
        self.clusters.stop()
        self.save()
        self.pool.close()


def load_or_build_calibration(
    config: OracleConfig, pool: GroundTruthPool, files: ExpertFiles, progress: Callable[[str], None]
) -> CalibrationSet:
    """The cached calibration set if it was built from the same experts and settings, else a new one.

    A new calibration set also discards the persisted rating window and clusters built on the old.
    """
    info = pool.info
    gammas = set(info.expert_gammas)
    if len(gammas) > 1:
        log.warning("experts were trained with different gammas %s; returns use the first", sorted(gammas))
    gamma = info.expert_gammas[0] if info.expert_gammas else config.default_gamma
    settings = {
        "env": config.env_id,
        "experts": files.fingerprint(),
        "segment_length": config.segment_length,
        "steps": config.calibration_steps,
        "segments": config.calibration_segments,
        "seed": config.seed,
        "gamma": gamma,
    }
    fingerprint = json.dumps(settings, sort_keys=True)
    path: Path = config.env_state_dir / "calibration.npz"
    if path.is_file():
        cached = CalibrationSet.load(path)
        if cached.fingerprint == fingerprint:
            progress(f"calibration: {len(cached)} segments from {path}")
            return cached
        progress("calibration: experts or settings changed, rebuilding")
    for stale in ("rating_window.npz", "clusters.npz"):
        (config.env_state_dir / stale).unlink(missing_ok=True)
    sources: list[Path | None] = [*files.checkpoints, *files.experts, None]
    progress(f"calibration: collecting {config.calibration_steps} steps from each of {len(sources)} policies")
    futures = [
        pool.submit("collect", source, config.calibration_steps, config.seed + i) for i, source in enumerate(sources)
    ]
    trajectories = [future.result() for future in futures]
    calibration = build_calibration_set(
        trajectories,
        segment_length=config.segment_length,
        segments_per_source=config.calibration_segments,
        gamma=gamma,
        fingerprint=fingerprint,
        seed=config.seed,
    )
    calibration.save(path)
    progress(f"calibration: {len(calibration)} segments saved to {path}")
    return calibration
