"""The ground-truth world of one environment: what any answerer knows, without a teacher.

The simulated oracle adds its teacher and rating bins on top; the labelling server shows people what
this world replays and rolls out. It holds the simulation workers (true rewards of replayed
segments, expert and random rollouts), the calibration set and the k-means clusters of (state,
action) pairs, and persists the last two.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from threadpoolctl import ThreadpoolController

from experts.loading import ExpertFiles
from ground_truth.calibration import CalibrationSet, build_calibration_set
from ground_truth.clusters import ClusterModel, StateActionClusters
from ground_truth.config import WorldConfig
from ground_truth.plausibility import Plausibility
from ground_truth.pool import EnvInfo, GroundTruthPool
from ground_truth.progress import ProgressReport
from protocol import (
    ACTING_TYPES,
    AnswerError,
    Description,
    ErrorCode,
    FeedbackType,
    ItemError,
    Query,
    Segment,
    SimState,
)
from simulation.simulators import Rollout

log = logging.getLogger(__name__)

CALIBRATION_FILE = "calibration.npz"
CLUSTERS_FILE = "clusters.npz"


class World:
    """Simulation workers, calibration set and clusters of one environment.

    Build it with ``World.create``; ``close`` persists the clusters and stops the workers.

    Args:
        config: what it is built from.
        pool: simulators and experts (worker processes).
        calibration: the calibration set.
        fresh_calibration: whether the calibration set was built now (state kept on top of an
            older one is stale).
        progress: where the progress lines of the clustering go.
    """

    def __init__(
        self,
        config: WorldConfig,
        pool: GroundTruthPool,
        calibration: CalibrationSet,
        *,
        fresh_calibration: bool,
        progress: Callable[[str], None] = log.info,
    ) -> None:
        self.config = config
        self.pool = pool
        self.calibration = calibration
        self.fresh_calibration = fresh_calibration
        path = config.env_state_dir / CLUSTERS_FILE
        pairs = len(calibration.rewards)
        what = (
            f"clusters: loading {path}"
            if path.is_file()
            else f"clusters: fitting {min(config.n_clusters, pairs):,} k-means clusters to {pairs:,} calibration "
            "(state, action) pairs"
        )
        with ProgressReport(progress, what):
            self.clusters = StateActionClusters(
                calibration.observations,
                calibration.actions,
                calibration.rewards,
                n_clusters=config.n_clusters,
                buffer_size=config.cluster_buffer,
                refit_every=config.refit_every,
                seed=config.seed,
                path=path,
            )
        self.clusters.start()
        self.plausibility = Plausibility.from_steps(calibration.observations, calibration.rewards)
        self.implausible_segments = 0
        """Replayed segments kept out of the shared state (``observe``)."""
        if not self.info.expert_names:
            log.warning(
                "no experts for %s: demonstrations and corrections cannot be answered "
                "(pass --expert-dir; oracle-demo trains one into demo_experts/)",
                config.env_id,
            )

    @classmethod
    def create(cls, config: WorldConfig, *, progress: Callable[[str], None] = log.info) -> World:
        """Start the workers, load or build the calibration set, and make the world."""
        files = ExpertFiles.find(config.expert_dir, config.env_id)
        workers = f"{config.n_workers} simulation workers" if config.n_workers else "the simulator (inline)"
        experts = f"{len(files.experts)} experts" if files.experts else "no experts"
        with ProgressReport(progress, f"starting {workers} with {experts} of {config.env_id}"):
            pool = GroundTruthPool(config.env_id, files.experts, files.checkpoints, n_workers=config.n_workers,
                                   rtol=config.replay_rtol, atol=config.replay_atol)  # fmt: skip
        try:
            calibration, fresh = load_or_build_calibration(config, pool, files, progress)
            world = cls(config, pool, calibration, fresh_calibration=fresh, progress=progress)
        except BaseException as error:
            pool.close(wait=isinstance(error, Exception))  # interrupted (a signal): no result is wanted
            raise
        if config.blas_threads is not None:
            ThreadpoolController().limit(limits=config.blas_threads)  # process-wide, from now on
        return world

    # --- what every answerer checks first ---------------------------------------------------------

    @property
    def env_id(self) -> str:
        return self.config.env_id

    @property
    def info(self) -> EnvInfo:
        return self.pool.info

    def check_environment(self, query: Query) -> None:
        """Raise ``AnswerError`` (``wrong_environment``) for a query about another environment."""
        if query.env_id != self.env_id:
            raise AnswerError(ErrorCode.WRONG_ENVIRONMENT,
                              f"this answerer is for {self.env_id!r}, the query is about {query.env_id!r}")  # fmt: skip

    def servable(self, types: Sequence[FeedbackType]) -> tuple[FeedbackType, ...]:
        """``types`` less those answered with behaviour (they need experts) when none are loaded."""
        return tuple(t for t in types if t not in ACTING_TYPES or self.info.expert_names)

    def require_experts(self, feedback_type: FeedbackType) -> None:
        """Raise ``AnswerError`` (``no_expert_available``) when no expert is loaded."""
        if self.info.expert_names:
            return
        where = (
            f"no *.zip or *.policy.npz expert in {self.config.expert_dir / self.env_id}"
            if self.config.expert_dir
            else "it was started with --no-experts"
        )
        raise AnswerError(
            ErrorCode.NO_EXPERT_AVAILABLE,
            f"{feedback_type.value} needs expert policies and none are loaded for {self.env_id}: "
            f"{where}. Train them (oracle-train-experts; oracle-demo trains a small one) or pass --expert-dir.",
        )

    # --- simulation -------------------------------------------------------------------------------

    def replay(self, segments: Sequence[Segment]) -> list[np.ndarray]:
        """The true rewards ``(T,)`` of each segment (``ItemError`` for the first that does not replay)."""
        return self.start_replay(segments)()

    def replay_pairs(self, segments: Sequence[Segment]) -> list[np.ndarray]:
        """Replay the flattened segments of pairs; errors name the pair and which of its segments."""
        try:
            return self.replay(segments)
        except ItemError as error:
            side = "first" if error.index % 2 == 0 else "second"
            raise ItemError(error.index // 2, f"{side} segment: {error.detail}", error.code) from None

    def start_replay(self, segments: Sequence[Segment]) -> Callable[[], list[np.ndarray]]:
        """``replay``, started: call the result to wait (so that other work can run meanwhile)."""
        return self.pool.replay_segments(segments)

    def best_expert_rollouts(self, starts: Sequence[SimState], horizons: Sequence[int]) -> Callable[[], list[Rollout]]:
        """Start every expert from each start; call the result to wait for, per start, the rollout
        of at most ``horizons[i]`` steps with the highest discounted return (the calibration's gamma)."""
        return self.pool.best_expert_rollouts(starts, horizons, self.calibration.gamma)

    def random_rollouts(self, starts: Sequence[SimState], horizon: int, seed: int) -> list[Rollout]:
        """Uniformly random behaviour from each start."""
        return self.pool.random_rollouts(starts, horizon, seed)

    def check_starts(self, starts: Sequence[SimState]) -> None:
        """Raise ``ItemError`` for the first start state that does not restore."""
        self.pool.random_rollouts(starts, 1, 0)

    def rollouts(self, starts: Sequence[SimState], horizon: int, *, seed: int) -> list[list[Rollout]]:
        """Per start state: every expert's rollout, then one of random behaviour (``ItemError`` for a
        start that does not restore)."""
        experts = range(len(self.info.expert_names))
        waits = [self.pool.expert_rollouts(e, starts, horizon) for e in experts]
        waits.append(self.pool.start_random_rollouts(starts, horizon, seed))
        per_policy = [wait() for wait in waits]
        return [[rollouts[i] for rollouts in per_policy] for i in range(len(starts))]

    # --- clusters ---------------------------------------------------------------------------------

    @property
    def cluster_model(self) -> ClusterModel:
        """The current cluster model (a later query may see a newer one: keep this one for a query)."""
        return self.clusters.model

    def assign(self, segment: Segment, model: ClusterModel) -> np.ndarray:
        """The cluster of each of the segment's (state, action) pairs under ``model``."""
        return self.clusters.assign(segment.observations, segment.actions, model)

    def description(self, model: ClusterModel, assignments: np.ndarray, rewards: np.ndarray) -> Description:
        """The ``Description`` of pairs with these cluster ``assignments`` under ``model``, the
        clusters (ascending ids) judged ``rewards`` (by the teacher, or by people)."""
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

    @staticmethod
    def cluster_reward_range(model: ClusterModel) -> tuple[float, float]:
        """Lowest and highest mean reward of the populated clusters of ``model`` (the range judged
        cluster rewards are bounded to)."""
        populated = model.mean_rewards()[model.counts > 0]
        return float(populated.min()), float(populated.max())

    def plausible(self, segments: Sequence[Segment], rewards: Sequence[np.ndarray]) -> list[bool]:
        """Per replayed segment: whether its steps may enter shared state (``Plausibility``).
        Counts those that may not."""
        verdicts = [self.plausibility.segment(s.observations, r) for s, r in zip(segments, rewards, strict=True)]
        if not all(verdicts):
            self.implausible_segments += verdicts.count(False)
            log.warning("%d of %d segments replayed but are implausible: kept out of the shared state",
                        verdicts.count(False), len(verdicts))  # fmt: skip
        return verdicts

    def observe(self, segments: Sequence[Segment], rewards: Sequence[np.ndarray]) -> None:
        """Let the k-means buffer follow the segments answerers were asked about (pass only
        plausible ones: see ``plausible``)."""
        if not segments:
            return
        observations = np.concatenate([s.observations for s in segments]).astype(np.float64)
        actions = np.concatenate([s.actions for s in segments])
        self.clusters.add(observations, actions, np.concatenate(rewards))

    # --- state ------------------------------------------------------------------------------------

    def status(self) -> dict[str, object]:
        """Numbers for an answerer's status key."""
        return {
            "calibration_segments": len(self.calibration),
            "calibration_steps": len(self.calibration.rewards),
            "calibration_sources": len(self.calibration.sources),
            "gamma": self.calibration.gamma,
            "clusters": self.clusters.model.n_clusters,
            "cluster_buffer": self.clusters.buffered,
            "cluster_version": self.clusters.model.version,
            "cluster_refits": self.clusters.refits,
            "cluster_dropped_batches": self.clusters.dropped_batches,
            "implausible_segments": self.implausible_segments,
            "experts": list(self.info.expert_names),
            "expert_algorithms": list(self.info.expert_algorithms),
            "workers": self.pool.n_workers,
            "workers_alive": self.pool.alive_workers(),
            "worker_restarts": self.pool.restarts,
            "simulation_tasks_dropped": self.pool.dropped,
        }

    def save(self, *, wait: bool = True) -> None:
        """Persist the clusters (``wait=False``: skip them if they are being updated)."""
        self.clusters.save(wait=wait)

    def close(self) -> None:
        """Stop the cluster thread, persist, and stop the workers."""
        self.clusters.stop()
        self.save()
        self.pool.close()


def load_or_build_calibration(
    config: WorldConfig, pool: GroundTruthPool, files: ExpertFiles, progress: Callable[[str], None]
) -> tuple[CalibrationSet, bool]:
    """The cached calibration set if it was built from the same experts and settings, else a new one
    (then True; the persisted clusters built on the old one are discarded)."""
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
    path: Path = config.env_state_dir / CALIBRATION_FILE
    if path.is_file():
        cached = CalibrationSet.load(path)
        if cached.fingerprint == fingerprint:
            progress(f"calibration: {len(cached)} segments from {path}")
            return cached, False
        progress("calibration: experts or settings changed, rebuilding")
    (config.env_state_dir / CLUSTERS_FILE).unlink(missing_ok=True)
    sources: list[Path | None] = [*files.checkpoints, *files.experts, None]
    progress(f"calibration: collecting {config.calibration_steps:,} steps from each of {len(sources)} policies "
             f"({len(files.checkpoints)} checkpoints, {len(files.experts)} experts, random actions)")  # fmt: skip
    already = pool.collected_steps()
    done = lambda: pool.collected_steps() - already  # noqa: E731
    total = config.calibration_steps * len(sources)
    with ProgressReport(progress, "calibrating the rating bins", total=total, unit="steps", done=done):
        futures = [pool.collect(source, config.calibration_steps, config.seed + i) for i, source in enumerate(sources)]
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
    return calibration, True
