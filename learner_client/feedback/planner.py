"""Choosing and sending queries in a thread of its own, so the agent's steps never pay for it.

The training callback only tells the planner how many items the schedule wants by now
(``request``); the planner picks the type and the segments (which scores candidates with the
reward models) and hands the query to the dispatcher.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.threads import lower_priority
from learner_client.config import FeedbackSchedule, TypePhase
from learner_client.feedback.dispatcher import QueryDispatcher
from learner_client.feedback.selection import (
    PredictionCache,
    SegmentChoice,
    TypeChooser,
    TypeDecision,
    UncertaintyProgress,
    build_query,
    select_items,
    type_uncertainties,
)
from learner_client.reward.joint import JointReward
from learner_client.segments import SegmentPool
from protocol import FeedbackType
from protocol.kinds import KINDS

log = logging.getLogger(__name__)

STATUS_EVERY_S = 60.0
"""How often the answerers' status is logged in the run's database (one short ask of each)."""


@dataclass(frozen=True)
class PlannedQuery:
    """A query the planner sent: the agent's step when it was planned, and the type choice behind it."""

    step: int
    items: int
    decision: TypeDecision


class QueryPlanner:
    """Keeps the asked items on schedule, within ``max_in_flight`` unanswered queries.

    Args:
        env_id: the environment queries are about.
        pool: recorded segments.
        schedule: items to have asked by each step.
        chooser: picks the feedback type.
        segment_choice: picks the segments.
        items_per_query: items in one query.
        max_in_flight: queries sent and unanswered, at most.
        dispatcher: sends queries.
        joint_reward: the published reward models (for uncertainty and disagreement).
        already_asked: items asked (and not failed) before this process started (a resumed run).
        seed: for the segment choice.
        yields: training items per answered item, per type, read at each choice (the trainer's
            ``yields``), for a chooser that scores per asked item (None: not counted).
        phases: which types may be asked from which fraction of the schedule's steps on (none:
            all of the chooser's types throughout).
        progress: weighs each type by how far its uncertainty fell while it was asked (None: not).
    """

    def __init__(
        self,
        env_id: str,
        pool: SegmentPool,
        schedule: FeedbackSchedule,
        chooser: TypeChooser,
        segment_choice: SegmentChoice,
        items_per_query: int,
        max_in_flight: int,
        dispatcher: QueryDispatcher,
        joint_reward: JointReward,
        already_asked: int = 0,
        seed: int = 0,
        yields: Callable[[], Mapping[FeedbackType, float]] | None = None,
        phases: Sequence[TypePhase] = (),
        progress: UncertaintyProgress | None = None,
    ) -> None:
        self.env_id, self.pool, self.schedule, self.chooser = env_id, pool, schedule, chooser
        self.segment_choice, self.items_per_query, self.max_in_flight = segment_choice, items_per_query, max_in_flight
        self.dispatcher, self.joint_reward, self.yields = dispatcher, joint_reward, yields
        self.phases, self.progress = tuple(phases), progress
        self.asked_per_type: dict[FeedbackType, int] = dict.fromkeys(chooser.types, 0)
        self.planned: deque[PlannedQuery] = deque(maxlen=10_000)
        """The queries sent and their type choices, oldest first, until taken (``take_planned``)."""
        self.chosen_per_type: dict[FeedbackType, int] = dict.fromkeys(chooser.types, 0)
        """Queries sent per type (``asked_per_type`` counts their items)."""
        self.planning_s = 0.0
        self.planning_cpu_s = 0.0
        """CPU time of the planning thread (``planning_s`` is its wall time, waits on answerers included)."""
        self._asked = already_asked
        self._step = 0
        self._rng = np.random.default_rng(seed)
        self._cache = PredictionCache()
        self._asked_segments: set[int] = set()
        self._status_kept_at: float | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="query-planner", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        """End the planning thread: no query is sent after it returns, unless ``timeout_s`` passed
        with the thread still choosing one."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout_s)

    def request(self, step: int) -> None:
        """The agent has taken ``step`` steps (cheap: called from the training loop)."""
        self._step = step
        self._wake.set()

    def take_planned(self) -> list[PlannedQuery]:
        """The queries planned since the last call (safe beside the planning thread)."""
        taken = []
        while True:
            try:
                taken.append(self.planned.popleft())
            except IndexError:  # empty (another thread may have taken the last one meanwhile)
                return taken

    def asked_items(self) -> int:
        """Items asked and not failed (failed queries give their budget back)."""
        return self._asked - self.dispatcher.stats.failed_items

    def _run(self) -> None:
        lower_priority()
        cpu_at_start = time.thread_time()
        while not self._stop.is_set():
            self.planning_cpu_s = time.thread_time() - cpu_at_start
            self._wake.wait(timeout=1.0)  # also wakes to refill after answers free in-flight slots
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                started = time.perf_counter()
                self.plan(self._step)
                self.planning_s += time.perf_counter() - started
            except Exception:  # a failed choice must not end the asking for the rest of the run
                log.exception("query planning failed")

    def _gates(self) -> dict[FeedbackType, float] | None:
        """Each trained type's validation gate in the published snapshot (None: ungated)."""
        snapshot = self.joint_reward.snapshot
        gates = self.joint_reward.gates_of(snapshot)
        if snapshot is None or gates is None:
            return None
        return dict(zip(snapshot.trained, gates.tolist(), strict=True))

    def allowed_types(self, step: int) -> tuple[FeedbackType, ...]:
        """The types the phase of ``step`` allows (all of the chooser's before the first phase)."""
        progress = step / self.schedule.total_timesteps
        current = [p for p in self.phases if p.start <= progress]
        return current[-1].types if current else self.chooser.types

    def plan(self, step: int) -> int:
        """Send queries until the schedule's target for ``step`` is met (or the pool, the
        in-flight limit or the answerers stop it); return how many were sent.

        Segments already asked about are not asked again. A type no live answerer serves is not
        chosen, nor one the current phase (``phases``) leaves out. Under the uncertainty choice, a
        type never asked goes first; one asked but still without a model (answers in flight, or
        none labelled, e.g. corrections that found nothing better) comes last, so it cannot take
        the whole budget.
        """
        target = self.schedule.target(step)
        served = self.dispatcher.served_types()
        allowed = self.allowed_types(step)
        available = {t for t in served if t in allowed}
        sent = 0
        while self.asked_items() < target and self.dispatcher.pending() < self.max_in_flight:
            candidates = [c for c in self.pool.snapshot() if c.sequence not in self._asked_segments]
            shortfall = target - self.asked_items()
            recent = candidates[-64:]
            uncertainties = type_uncertainties(self.joint_reward, recent, self.chooser.types, self._cache)
            for asked_type, asked in self.asked_per_type.items():
                if asked and not np.isfinite(uncertainties.get(asked_type, np.inf)):
                    uncertainties[asked_type] = 0.0
            yields = None if self.yields is None else self.yields()
            progress = None
            if self.progress is not None:
                progress = self.progress.factors(self.joint_reward, recent, uncertainties, self.asked_per_type)
            feedback_type = self.chooser.choose(
                uncertainties, available, self._gates(), self.asked_per_type, yields, progress
            )
            if feedback_type is None:
                break  # no live answerer serves any of our types (yet)
            n = min(self.items_per_query, shortfall)
            per_item = KINDS[feedback_type].segments_per_item
            if len(candidates) < n * per_item:
                break  # wait for fresh behaviour rather than ask about the same segments again
            items = select_items(
                feedback_type, candidates, n, self.segment_choice, self.joint_reward, self._rng, cache=self._cache
            )
            if not items:
                break
            query = build_query(uuid.uuid4().hex[:16], self.env_id, feedback_type, items)
            self.dispatcher.store.add_recordings(query, items)  # true rewards and next observations, for the export
            self.dispatcher.submit(query, len(items))
            self._asked_segments.update(s.sequence for item in items for s in item)
            self._asked += len(items)
            self.asked_per_type[feedback_type] += len(items)
            self.chosen_per_type[feedback_type] += 1
            if self.chooser.last is not None:
                self.planned.append(PlannedQuery(step, len(items), self.chooser.last))
            sent += 1
        if served:
            self._keep_answerer_status()
        return sent

    def _keep_answerer_status(self) -> None:
        """Log the answerers' status (teacher settings, rating bins) every ``STATUS_EVERY_S``: the
        exported dataset's metadata; the bins move as an oracle sees more returns."""
        now = time.monotonic()
        if self._status_kept_at is not None and now - self._status_kept_at < STATUS_EVERY_S:
            return
        self._status_kept_at = now
        for status in self.dispatcher.client.answerers(timeout=2.0).values():
            self.dispatcher.store.add_answerer_status(status)
