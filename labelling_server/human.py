"""People as an answerer of the feedback protocol, behind the same service as the oracle.

``HumanAnswerer.answer`` checks a query exactly as the oracle does (same environment check, same
replay of every segment in the world's own simulator, same error codes and messages), lets the
type's view (``labelling_server.views``) start rendering what a person must see, queues a ``Task``
on the board and waits for people to answer every item. The view turns their answers into the same
reply message the oracle sends.

What people see beyond the query itself comes from here too: the environment's real time (clips'
``fps``), the behaviours offered for demonstrations and corrections on continuous control (with
checkpoints rolled out in a worker process of its own) and the members shown for each cluster
(pieces of behaviour from the calibration policies, run again in a background worker, and from
the segments asked about).
"""

from __future__ import annotations

import base64
import functools
import logging
import threading
from collections import OrderedDict
from concurrent.futures import Future
from typing import Any

import numpy as np

from experts.loading import ExpertFiles
from ground_truth.clusters import ClusterModel
from ground_truth.world import World
from labelling_server.behaviours import Behaviour, choose_behaviours
from labelling_server.board import BoardError, Task, TaskBoard
from labelling_server.members import ClusterMembers, Piece
from labelling_server.play import PlaySession, action_keys, action_names
from labelling_server.render import RenderPool, steps_per_second
from labelling_server.rollouts import RolloutPool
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

log = logging.getLogger(__name__)

MAX_DRIVES = 32
"""Most keyboard drives open at once (each holds a simulator)."""
RECENT_REPLIES = 1024
"""Replies kept for askers that re-send a query whose reply they lost."""
MEMBERS_SHOWN = 2
"""Members of each cluster shown beside its steps in the segment."""
MEMBER_SECONDS = 0.25
"""A member's clip shows this much of real time on either side of its step..."""
MEMBER_STEPS = (3, 6)
"""...but at least and at most this many steps (Hopper: 6 steps, 0.05 s; highway-env: 3 steps, 3 s):
software rendering costs 40-230 ms a frame, and an item may show a dozen clusters."""
PIECE_STEPS = 50
"""Counted steps per piece of the calibration policies' runs."""
ROLLOUT_WAIT_S = 120.0
"""Longest a query waits for the checkpoints' rollouts (then they are left out)."""
REGION_TYPES = (FeedbackType.DESCRIPTION, FeedbackType.DESCRIPTIVE_PREFERENCE)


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
        sim = make_simulator(world.env_id)
        try:
            self.fps = steps_per_second(world.env_id, sim.env)
            """Steps per simulated second: clips play at it by default."""
            if self.discrete:
                self.actions = action_keys(action_names(sim))
        finally:
            sim.close()
        window = int(np.clip(round(MEMBER_SECONDS * self.fps), *MEMBER_STEPS))
        self._member_window = window
        self.offered: tuple[Behaviour, ...] = ()
        """What people choose among for demonstrations and corrections (continuous control)."""
        self._pools: list[RolloutPool] = []
        self._closing = False
        self._checkpoint_rollouts: RolloutPool | None = None
        if not self.discrete and any(t in ACTING_TYPES for t in types):
            self.offered = choose_behaviours(world.config.expert_dir, world.env_id, world.info.expert_names)
            checkpoints = [b.checkpoint for b in self.offered if b.checkpoint is not None]
            if checkpoints:
                self._checkpoint_rollouts = RolloutPool(world.env_id, preload=checkpoints)
                self._pools.append(self._checkpoint_rollouts)
        self.members = ClusterMembers(world.clusters.features)
        if any(t in REGION_TYPES for t in types):
            self._run_calibration_policies(window)

    def _run_calibration_policies(self, context: int) -> None:
        """Run every calibration policy again (its seed, its steps) for members to show; in the
        background, adding each policy's pieces as it finishes."""
        pool = RolloutPool(self.world.env_id, background=True)
        self._pools.append(pool)
        config = self.world.config
        files = ExpertFiles.find(config.expert_dir, config.env_id)
        for i, source in enumerate([*files.checkpoints, *files.experts, None]):
            future = pool.pieces(source, config.calibration_steps, config.seed + i, PIECE_STEPS, context)
            future.add_done_callback(functools.partial(self._add_pieces, str(source or "random")))

    def _add_pieces(self, source: str, done: Future[list[Piece]]) -> None:
        if done.cancelled() or self._closing:
            return
        error = done.exception()
        if error is not None:
            log.error("cluster members: running %s failed: %s", source, error)
            return
        self.members.add(done.result(), keep=True)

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
            "clips_waiting": len(self.renders.waiting()),
            "clusters": self.world.cluster_model.n_clusters,
            "experts": list(self.world.info.expert_names),
            "behaviours": [b.label for b in self.offered],
            "member_pairs": self.members.pairs,
            "steps_per_second": self.fps,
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

    def clip(self, start: SimState, actions: np.ndarray, skip: int = 0, background: bool = False) -> dict[str, Any]:
        """A clip for the page (rendering starts now): its key, steps shown and real time."""
        key = self.renders.clip(start, actions, skip, background=background)
        return {"clip": key, "steps": len(actions) - skip, "fps": self.fps}

    def region(self, segment: Segment, assignments: np.ndarray, model: ClusterModel) -> dict[str, Any]:
        """The segment's clip and, per cluster it passes through: its steps here, its size, and
        clips of its members nearest its centre (``mark``: the member's frame), rendered after
        the clips an item shows first."""
        shown = self.clip(segment.start, segment.actions)
        window = self._member_window
        clusters = []
        for c in np.unique(assignments):
            members = []
            near = self.members.nearest(model, int(c), MEMBERS_SHOWN, 2 * window, besides=shown["clip"])
            for member in near:
                start, actions, skip, mark = member.clip_spec(window, window)
                members.append({**self.clip(start, actions, skip, background=True), "mark": mark})
            here = np.flatnonzero(assignments == c).tolist()
            clusters.append({"cluster_id": int(c), "steps": here, "size": int(model.counts[c]), "members": members})
        return {**shown, "clusters": clusters}

    def behaviours(self, starts: list[SimState], horizon: int, seed: int) -> list[list[tuple[str, Rollout]]]:
        """Per start: each offered behaviour's label and rollout of at most ``horizon`` steps.

        Raises:
            ItemError: a start that does not restore (as the oracle says it).
        """
        checkpoints = [b.checkpoint for b in self.offered if b.checkpoint is not None]
        pending = None
        if checkpoints and self._checkpoint_rollouts is not None:
            pending = self._checkpoint_rollouts.rollouts(checkpoints, starts, horizon)
        from_world = self.world.rollouts(starts, horizon, seed=seed)  # per start: each expert, then random
        from_checkpoints: list[list[Rollout]] | None = None
        if pending is not None:
            try:
                from_checkpoints = pending.result(timeout=ROLLOUT_WAIT_S)
            except Exception:  # a dead worker must not fail the query: the others are offered
                log.exception("checkpoint rollouts failed; offering the world's behaviours only")
        labelled: list[list[tuple[str, Rollout]]] = []
        for i, rollouts in enumerate(from_world):
            per_start, n = [], 0
            for behaviour in self.offered:
                if behaviour.checkpoint is not None:
                    if from_checkpoints is not None:
                        per_start.append((behaviour.label, from_checkpoints[n][i]))
                    n += 1
                else:
                    per_start.append((behaviour.label, rollouts[-1 if behaviour.expert is None else behaviour.expert]))
            labelled.append(per_start)
        return labelled

    def candidates(self, labelled: list[tuple[str, Rollout]], seed: str) -> tuple[list[dict[str, Any]], list[Rollout]]:
        """Behaviours to choose among, shuffled (fixed per query) so the best is not always last,
        each shown with its source."""
        order = np.random.default_rng(list(seed.encode())).permutation(len(labelled))
        shuffled = [labelled[i] for i in order]
        shown = [{**self.clip(r.start, r.actions), "source": label} for label, r in shuffled]
        return shown, [r for _, r in shuffled]

    def remember(self, segments: list[Segment]) -> None:
        """Keep segments people were asked about: their pairs may represent clusters later."""
        self.members.add([Piece(s.start, s.observations, s.actions, len(s)) for s in segments])

    def close(self) -> None:
        """Stop the worker processes of its own (rollouts of checkpoints and calibration policies)."""
        self._closing = True
        for pool in self._pools:
            pool.close()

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
