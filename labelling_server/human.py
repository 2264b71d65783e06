"""People as an answerer of the feedback protocol, behind the same service as the oracle.

``HumanAnswerer.answer`` checks a query exactly as the oracle does (same environment check, same
replay of every segment in the world's own simulator, same error codes and messages), lets the
type's view (``labelling_server.views``) start rendering what a person must see, queues a ``Task``
on the board and waits for people to answer every item. The view turns their answers into the same
reply message the oracle sends.
"""

from __future__ import annotations

import base64
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from ground_truth.world import World
from labelling_server.board import BoardError, Task, TaskBoard
from labelling_server.play import PlaySession, action_keys, action_names
from labelling_server.render import RenderPool
from labelling_server.views import VIEWS
from protocol import (
    ErrorCode,
    FeedbackType,
    Query,
    Reply,
    Segment,
    SimState,
)
from protocol.errors import AnswerError
from protocol.kinds import ACTING_TYPES, QUERY_TYPES
from simulation.simulators import Rollout, make_simulator

MAX_DRIVES = 32
"""Most keyboard drives open at once (each holds a simulator)."""
RECENT_REPLIES = 1024
"""Replies kept for askers that re-send a query whose reply they lost."""


class HumanAnswerer:
    """Answers queries of ``types`` by asking people.

    Args:
        world: the environment's ground truth (replay checks, expert and random behaviours, clusters).
        answerer_id: written into every reply.
        renders: renders the clips people see.
        board: the queue people take tasks from.
        types: the feedback types people answer here (the others get ``unsupported_type``).
        render_size: frame size of keyboard drives.
        web_url: where people open the page (reported in the status).
    """

    def __init__(
        self,
        world: World,
        answerer_id: str,
        renders: RenderPool,
        board: TaskBoard,
        types: tuple[FeedbackType, ...],
        render_size: int = 240,
        web_url: str = "",
    ) -> None:
        self.world = world
        self.answerer_id = answerer_id
        self.renders = renders
        self.board = board
        self.asked_types = types
        self.render_size = render_size
        self.web_url = web_url
        self.discrete = world.info.discrete
        self._drives: dict[tuple[str, int], PlaySession] = {}
        self._drives_lock = threading.Lock()
        self._recent: OrderedDict[tuple[FeedbackType, str], Reply] = OrderedDict()
        self._recent_lock = threading.Lock()
        self.actions: list[dict[str, object]] = []
        if self.discrete:
            sim = make_simulator(world.env_id)
            try:
                self.actions = action_keys(action_names(sim))
            finally:
                sim.close()

    # --- the Answerer protocol ------------------------------------------------------------------

    @property
    def env_id(self) -> str:
        return self.world.env_id

    @property
    def feedback_types(self) -> tuple[FeedbackType, ...]:
        """The asked types people can answer here: acting types need a keyboard drive (discrete
        actions) or experts' behaviours to choose from (continuous control)."""
        servable = self.discrete or bool(self.world.info.expert_names)
        return tuple(t for t in self.asked_types if t not in ACTING_TYPES or servable)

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
            "clusters": self.world.cluster_model.n_clusters,
            "experts": list(self.world.info.expert_names),
        }

    def answer(self, query: Query) -> Reply:
        """Queue the query for people and wait until every item is answered.

        Raises:
            AnswerError: as the oracle would (wrong environment, a segment that does not replay,
                no expert), ``unsupported_type`` for a type not asked of people here, and
                ``overloaded`` when the server shuts down first.
        """
        self.world.check_environment(query)
        feedback_type = query.feedback_type
        if feedback_type not in self.asked_types:
            raise AnswerError(
                ErrorCode.UNSUPPORTED_TYPE,
                f"this labelling server asks people for {', '.join(t.value for t in self.asked_types)}; "
                f"send {feedback_type.value} queries to another answerer (an oracle-server)",
            )
        if not isinstance(query, QUERY_TYPES[feedback_type]):
            raise AnswerError(ErrorCode.UNSUPPORTED_TYPE, f"not a query: {type(query).__name__}")
        if feedback_type in ACTING_TYPES and not self.discrete:
            self.world.require_experts(feedback_type)
        key = (feedback_type, query.query_id)
        with self._recent_lock:
            if key in self._recent:  # the asker lost our reply and asked again
                return self._recent[key]
        task = self.board.find(feedback_type, query.query_id)
        if task is None:
            view, private = VIEWS[feedback_type].prepare(self, query)  # an ItemError names the item
            task = self.board.add(Task(self.board.new_task_id(), feedback_type, query.query_id, view, private))
        try:
            answers = task.done.result()
        finally:
            self._close_drives(task.task_id)
        reply = VIEWS[feedback_type].reply(self, query, task, [a.value for a in answers])
        with self._recent_lock:
            self._recent[key] = reply
            while len(self._recent) > RECENT_REPLIES:
                self._recent.popitem(last=False)
        return reply

    # --- what people see ------------------------------------------------------------------------

    def clip(self, start: SimState, actions: np.ndarray) -> dict[str, Any]:
        return {"clip": self.renders.clip(start, actions), "steps": len(actions)}

    def region(self, segment: Segment, assignments: np.ndarray) -> dict[str, Any]:
        model = self.world.cluster_model
        clusters = [
            {"cluster_id": int(c), "steps": np.flatnonzero(assignments == c).tolist(), "size": int(model.counts[c])}
            for c in np.unique(assignments)
        ]
        return {**self.clip(segment.start, segment.actions), "clusters": clusters}

    def candidates(self, rollouts: list[Rollout], seed: str) -> tuple[list[dict[str, Any]], list[Rollout]]:
        """Rollouts to choose from, shuffled (fixed per query) so the first is not always an expert."""
        order = np.random.default_rng(list(seed.encode())).permutation(len(rollouts))
        shuffled = [rollouts[i] for i in order]
        return [self.clip(r.start, r.actions) for r in shuffled], shuffled

    # --- what people answer ---------------------------------------------------------------------

    def check_answer(self, task: Task, index: int, value: Any) -> Any:
        """The item's answer as the page sent it, checked (None: skipped); ``BoardError`` if invalid."""
        if value is None:
            return None
        if not 0 <= index < len(task.view):
            raise BoardError(400, f"item {index} does not exist: the task has {len(task.view)} items")
        return VIEWS[task.feedback_type].check(self, task, index, value)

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

    def open_drive(self, task_id: str, index: int) -> PlaySession | None:
        """The keyboard drive of a task's item, if one is open."""
        with self._drives_lock:
            return self._drives.get((task_id, index))

    def _close_drives(self, task_id: str) -> None:
        with self._drives_lock:
            for key in [k for k in self._drives if k[0] == task_id]:
                self._drives.pop(key).close()
