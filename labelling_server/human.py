"""People as an answerer of the feedback protocol, behind the same service as the oracle.

``HumanAnswerer.answer`` checks a query exactly as the oracle does (same environment check, same
replay of every segment in the oracle's own simulator, same error codes and messages), starts
rendering what a person must see, queues a ``Task`` on the board and waits for people to answer
every item. Their answers become the same reply messages the oracle sends.

What a person does per type:
- rating: a 1-10 score of a clip; comparison: first / second / equal of two clips.
- demonstration and correction, discrete actions (highway-env): the person drives the environment
  from the given state with the keyboard (a correction may also say "no better behaviour").
- demonstration and correction, continuous control: nobody can steer 17 joints by hand, so the
  person chooses the best of several behaviours from the same start state (each expert's rollout
  and one of random behaviour, in a shuffled order); a correction shows the original beside them
  and may say "none is better". The chosen rollout is returned, exactly as it was simulated.
- description: the segment's (state, action) pairs grouped by the cluster they fall in (the same
  k-means buffer as the oracle, fed by the segments asked about), each cluster shown through its
  member frames, scored 1-10; a score maps linearly onto the range of the clusters' mean rewards
  (1 = lowest, 10 = highest), so the reply has the oracle's units.
- descriptive preference: the two regions shown the same way, first / second / equal. A person
  judges the regions as a whole, so the descriptions in the reply carry rewards of 0.
"""

from __future__ import annotations

import base64
import threading
import zlib
from collections import OrderedDict
from typing import Any

import numpy as np

from labelling_server.board import BoardError, ItemAnswer, Task, TaskBoard
from labelling_server.play import PlaySession, action_keys, action_names
from labelling_server.render import RenderPool
from oracle_server.ground_truth import ItemError
from oracle_server.oracle import Oracle, OracleError
from oracle_server.simulator import Rollout, make_simulator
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

PAIRWISE = (FeedbackType.COMPARISON, FeedbackType.DESCRIPTIVE_PREFERENCE)
ACTING = (FeedbackType.DEMONSTRATION, FeedbackType.CORRECTION)
MAX_DRIVES = 32
"""Most keyboard drives open at once (each holds a simulator)."""
RECENT_REPLIES = 1024
"""Replies kept for askers that re-send a query whose reply they lost."""


class HumanAnswerer:
    """Answers queries of ``types`` by asking people.

    Args:
        ground: the oracle's machinery for this environment (simulators, experts, clusters); its
            simulated teacher is never asked.
        renders: renders the clips people see.
        board: the queue people take tasks from.
        types: the feedback types people answer here (the others get ``unsupported_type``).
        render_size: frame size of keyboard drives.
        web_url: where people open the page (reported in the status).
    """

    def __init__(
        self,
        ground: Oracle,
        renders: RenderPool,
        board: TaskBoard,
        types: tuple[FeedbackType, ...],
        render_size: int = 240,
        web_url: str = "",
    ) -> None:
        self.ground = ground
        self.renders = renders
        self.board = board
        self.asked_types = types
        self.render_size = render_size
        self.web_url = web_url
        self.discrete = ground.info.discrete
        self._drives: dict[tuple[str, int], PlaySession] = {}
        self._drives_lock = threading.Lock()
        self._recent: OrderedDict[tuple[FeedbackType, str], Reply] = OrderedDict()
        self._recent_lock = threading.Lock()
        self.actions: list[dict[str, object]] = []
        if self.discrete:
            sim = make_simulator(ground.env_id)
            try:
                self.actions = action_keys(action_names(sim))
            finally:
                sim.close()

    # --- the Answerer protocol ------------------------------------------------------------------

    @property
    def env_id(self) -> str:
        return self.ground.env_id

    @property
    def feedback_types(self) -> tuple[FeedbackType, ...]:
        """The asked types people can answer here: acting types need a keyboard drive (discrete
        actions) or experts' behaviours to choose from (continuous control)."""
        servable = self.discrete or bool(self.ground.info.expert_names)
        return tuple(t for t in self.asked_types if t not in ACTING or servable)

    def status(self) -> dict[str, object]:
        board = self.board.snapshot()
        return {
            "people": True,
            "web": self.web_url,
            "open_tasks": len(board["tasks"]),
            "waiting": board["waiting"],
            "answered_items": board["answered"],
            "labellers": len(board["answered_by"]),
            "expired_leases": board["expired_leases"],
            "clips_rendered": self.renders.rendered,
            "clusters": self.ground.clusters.model.n_clusters,
            "experts": list(self.ground.info.expert_names),
        }

    def answer(self, query: Query) -> Reply:
        """Queue the query for people and wait until every item is answered.

        Raises:
            OracleError: as the oracle would (wrong environment, a segment that does not replay,
                no expert), ``unsupported_type`` for a type not asked of people here, and
                ``overloaded`` when the server shuts down first.
        """
        self.ground.check_environment(query)
        feedback_type = query.feedback_type
        if feedback_type not in self.asked_types:
            raise OracleError(
                ErrorCode.UNSUPPORTED_TYPE,
                f"this labelling server asks people for {', '.join(t.value for t in self.asked_types)}; "
                f"send {feedback_type.value} queries to another answerer (an oracle-server)",
            )
        if feedback_type in ACTING and not self.discrete:
            self.ground.require_experts(feedback_type)
        key = (feedback_type, query.query_id)
        with self._recent_lock:
            if key in self._recent:  # the asker lost our reply and asked again
                return self._recent[key]
        task = self.board.find(feedback_type, query.query_id)
        if task is None:
            try:
                view, private = self._prepare(query)
            except ItemError as error:
                raise OracleError(error.code, str(error)) from None
            task = self.board.add(Task(self.board.new_task_id(), feedback_type, query.query_id, view, private))
        try:
            answers = task.done.result()
        finally:
            self._close_drives(task.task_id)
        reply = self._reply(query, task, answers)
        with self._recent_lock:
            self._recent[key] = reply
            while len(self._recent) > RECENT_REPLIES:
                self._recent.popitem(last=False)
        return reply

    # --- what people see ------------------------------------------------------------------------

    def _clip(self, start: SimState, actions: np.ndarray) -> dict[str, Any]:
        return {"clip": self.renders.clip(start, actions), "steps": len(actions)}

    def _region(self, segment: Segment, assignments: np.ndarray) -> dict[str, Any]:
        model = self.ground.clusters.model
        clusters = [
            {"cluster_id": int(c), "steps": np.flatnonzero(assignments == c).tolist(), "size": int(model.counts[c])}
            for c in np.unique(assignments)
        ]
        return {**self._clip(segment.start, segment.actions), "clusters": clusters}

    def _candidates(self, rollouts: list[Rollout], seed: str) -> tuple[list[dict[str, Any]], list[Rollout]]:
        """Rollouts to choose from, shuffled (fixed per query) so the first is not always an expert."""
        order = np.random.default_rng(list(seed.encode())).permutation(len(rollouts))
        shuffled = [rollouts[i] for i in order]
        return [self._clip(r.start, r.actions) for r in shuffled], shuffled

    def _prepare(self, query: Query) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """Check the query like the oracle does and start rendering; the view and private data per item."""
        ground = self.ground
        views: list[dict[str, Any]]
        private: list[dict[str, Any]]
        if isinstance(query, RatingQuery):
            ground.observe(query.segments, ground.pool.replay_segments(query.segments)(), None)
            return [self._clip(s.start, s.actions) for s in query.segments], [{} for _ in query.segments]
        if isinstance(query, ComparisonQuery | DescriptivePreferenceQuery):
            segments = [s for pair in query.pairs for s in pair]
            ground.observe(segments, ground.replay_pairs(segments), None)
            if isinstance(query, ComparisonQuery):
                views = [
                    {"first": self._clip(a.start, a.actions), "second": self._clip(b.start, b.actions)}
                    for a, b in query.pairs
                ]
                return views, [{} for _ in query.pairs]
            model = ground.clusters.model
            views, private = [], []
            for a, b in query.pairs:
                first = ground.clusters.assign(a.observations, a.actions, model)
                second = ground.clusters.assign(b.observations, b.actions, model)
                views.append({"first": self._region(a, first), "second": self._region(b, second)})
                private.append({"model": model, "first": first, "second": second})
            return views, private
        if isinstance(query, DescriptionQuery):
            ground.observe(query.segments, ground.pool.replay_segments(query.segments)(), None)
            model = ground.clusters.model
            views, private = [], []
            for segment in query.segments:
                assignments = ground.clusters.assign(segment.observations, segment.actions, model)
                views.append(self._region(segment, assignments))
                private.append({"model": model, "assignments": assignments})
            return views, private
        if isinstance(query, DemonstrationQuery):
            starts, horizon = list(query.starts), query.horizon
            if self.discrete:
                ground.pool.random_rollouts(starts, 1, 0)  # checks every start restores, as the oracle's rollouts do
                no_actions = np.zeros(0, dtype=np.int64)
                views = [
                    {"start": self._clip(s, no_actions), "drive": True, "horizon": horizon, "actions": self.actions}
                    for s in starts
                ]
                return views, [{"start": s, "horizon": horizon} for s in starts]
            views, private = [], []
            for i, rollouts in enumerate(ground.rollouts(starts, horizon, seed=zlib.crc32(query.query_id.encode()))):
                shown, kept = self._candidates(rollouts, f"{query.query_id}/{i}")
                views.append(
                    {
                        "start": self._clip(starts[i], np.zeros((0, *ground.info.action_shape), np.float32)),
                        "candidates": shown,
                        "horizon": horizon,
                    }
                )
                private.append({"rollouts": kept})
            return views, private
        if isinstance(query, CorrectionQuery):
            segments = list(query.segments)
            ground.observe(segments, ground.pool.replay_segments(segments)(), None)
            if self.discrete:
                views = [
                    {
                        "original": self._clip(s.start, s.actions),
                        "drive": True,
                        "horizon": len(s),
                        "actions": self.actions,
                    }
                    for s in segments
                ]
                return views, [{"start": s.start, "horizon": len(s)} for s in segments]
            views, private = [], []
            longest = max(len(s) for s in segments)
            for i, rollouts in enumerate(
                ground.rollouts([s.start for s in segments], longest, seed=zlib.crc32(query.query_id.encode()))
            ):
                shown, kept = self._candidates(
                    [r.truncated(len(segments[i])) for r in rollouts], f"{query.query_id}/{i}"
                )
                views.append({"original": self._clip(segments[i].start, segments[i].actions), "candidates": shown})
                private.append({"rollouts": kept})
            return views, private
        raise OracleError(ErrorCode.UNSUPPORTED_TYPE, f"not a query: {type(query).__name__}")

    # --- what people answer ---------------------------------------------------------------------

    def check_answer(self, task: Task, index: int, value: Any) -> Any:
        """The item's answer as the page sent it, checked (None: skipped); ``BoardError`` if invalid."""
        if value is None:
            return None
        if not 0 <= index < len(task.view):
            raise BoardError(400, f"item {index} does not exist: the task has {len(task.view)} items")
        kind, view = task.feedback_type, task.view[index]
        if kind is FeedbackType.RATING:
            if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= 10:
                raise BoardError(400, f"a rating is an integer from 1 to 10, got {value!r}")
            return value
        if kind in PAIRWISE:
            if value not in ("first", "second", "equal"):
                raise BoardError(400, f"answer first, second or equal, got {value!r}")
            return value
        if kind is FeedbackType.DESCRIPTION:
            scores = value.get("scores") if isinstance(value, dict) else None
            wanted = {str(c["cluster_id"]) for c in view["clusters"]}
            if not isinstance(scores, dict) or set(scores) != wanted:
                raise BoardError(400, f"score every cluster shown ({', '.join(sorted(wanted))}) from 1 to 10")
            if not all(isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= 10 for s in scores.values()):
                raise BoardError(400, "each cluster's score is an integer from 1 to 10")
            return {"scores": scores}
        # demonstration or correction
        if not isinstance(value, dict):
            raise BoardError(400, f"expected an object with choice, drive or none, got {value!r}")
        if value.get("none") is True and kind is FeedbackType.CORRECTION:
            return {"none": True}
        if "drive" in view:
            drive = self._drives.get((task.task_id, index))
            if value.get("drive") is not True or drive is None or drive.steps == 0:
                raise BoardError(400, "drive at least one step from the start state before submitting")
            task.private[index]["segment"] = drive.segment()
            return {"drive": True, "steps": drive.steps}
        choice = value.get("choice")
        count = len(view["candidates"])
        if not isinstance(choice, int) or isinstance(choice, bool) or not 0 <= choice < count:
            raise BoardError(400, f"choose one of the {count} behaviours (0-{count - 1})")
        return {"choice": choice}

    def drive(self, task: Task, index: int, action: int | None) -> dict[str, Any]:
        """Start (``action=None``: also restart) or step the keyboard drive of an item."""
        view = task.view[index] if 0 <= index < len(task.view) else None
        if view is None or "drive" not in view:
            raise BoardError(400, f"item {index} of task {task.task_id} is not driven with the keyboard")
        key = (task.task_id, index)
        with self._drives_lock:
            session = self._drives.get(key)
            if session is None:
                if len(self._drives) >= MAX_DRIVES:
                    raise BoardError(503, f"{MAX_DRIVES} drives are open already; finish one first")
                session = PlaySession(self.env_id, task.private[index]["start"], view["horizon"], self.render_size)
                self._drives[key] = session
        if action is None:
            frame = session.restart()
        else:
            try:
                frame = session.step(action)
            except ValueError as error:
                raise BoardError(400, str(error)) from None
        image = "data:image/jpeg;base64," + base64.b64encode(frame).decode()
        return {"image": image, "steps": session.steps, "horizon": session.horizon, "ended": session.ended}

    def _close_drives(self, task_id: str) -> None:
        with self._drives_lock:
            for key in [k for k in self._drives if k[0] == task_id]:
                self._drives.pop(key).close()

    def _reply(self, query: Query, task: Task, answers: list[ItemAnswer]) -> Reply:
        aid = self.ground.answerer_id
        values = [a.value for a in answers]
        if isinstance(query, RatingQuery):
            return RatingReply(query.query_id, aid, ratings=tuple(values))
        if isinstance(query, ComparisonQuery):
            return ComparisonReply(
                query.query_id, aid, preferences=tuple(None if v is None else Preference(v) for v in values)
            )
        if isinstance(query, DemonstrationQuery):
            return DemonstrationReply(
                query.query_id, aid, demonstrations=tuple(self._acted(task, i, v) for i, v in enumerate(values))
            )
        if isinstance(query, CorrectionQuery):
            corrections = tuple(
                None if v is None else Correction(None if v.get("none") else self._acted(task, i, v))
                for i, v in enumerate(values)
            )
            return CorrectionReply(query.query_id, aid, corrections=corrections)
        if isinstance(query, DescriptionQuery):
            return DescriptionReply(
                query.query_id, aid, descriptions=tuple(self._described(task, i, v) for i, v in enumerate(values))
            )
        if isinstance(query, DescriptivePreferenceQuery):
            judged: list[DescriptivePreference | None] = []
            for i, v in enumerate(values):
                if v is None:
                    judged.append(None)
                    continue
                private = task.private[i]
                regions = [
                    self.ground.description(private["model"], a, np.zeros(len(np.unique(a))))
                    for a in (private["first"], private["second"])
                ]
                judged.append(DescriptivePreference(Preference(v), regions[0], regions[1]))
            return DescriptivePreferenceReply(query.query_id, aid, preferences=tuple(judged))
        raise OracleError(ErrorCode.UNSUPPORTED_TYPE, f"not a query: {type(query).__name__}")

    def _acted(self, task: Task, index: int, value: dict[str, Any] | None) -> Segment | None:
        if value is None:
            return None
        private = task.private[index]
        if value.get("drive"):
            segment: Segment = private["segment"]
            return segment
        rollout: Rollout = private["rollouts"][value["choice"]]
        return rollout.to_segment()

    def _described(self, task: Task, index: int, value: dict[str, Any] | None) -> Description | None:
        if value is None:
            return None
        model, assignments = task.private[index]["model"], task.private[index]["assignments"]
        low, high = self.ground.cluster_reward_range(model)
        ids = np.unique(assignments)
        scores = np.array([value["scores"][str(int(c))] for c in ids], dtype=np.float64)
        return self.ground.description(model, assignments, low + (scores - 1.0) / 9.0 * (high - low))
