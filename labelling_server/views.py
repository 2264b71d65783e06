"""What a person sees and answers for each feedback type: one ``View`` per type.

A view prepares a query for people (checks it against the world as the oracle would, and starts
rendering its clips), checks each answer the page sends, and turns the answers into the reply the
oracle would send. ``VIEWS`` holds one per ``FeedbackType``; the page's side of each is the
matching entry of ``views`` and ``hints`` in ``static/label.js``.

What a person does per type:
- rating: a 1-10 score of a clip; comparison: first / second / equal of two clips.
- demonstration and correction, discrete actions (highway-env): the person drives the environment
  from the given state with the keyboard (a correction may also say "no better behaviour").
- demonstration and correction, continuous control: nobody can steer 17 joints by hand, so the
  person chooses the best of several behaviours from the same start state, each labelled with its
  source (checkpoints of one training run at about a third and two thirds of its training, the
  run's final expert, random actions: ``labelling_server.behaviours``), in a shuffled order; a
  correction shows the original beside them and may say "none is better". The chosen rollout is
  returned, exactly as it was simulated.
- description: the segment's (state, action) pairs grouped by the cluster they fall in (the same
  k-means buffer as the oracle, fed by the segments asked about), each cluster shown through its
  steps in this segment and short clips of its members nearest its centre elsewhere
  (``labelling_server.members``), with its size, and scored 1-10; a score maps linearly onto the
  range of the clusters' mean rewards (1 = lowest, 10 = highest), so the reply has the oracle's units.
- descriptive preference: the two regions shown the same way, first / second / equal. A person
  judges the regions as a whole, so the descriptions in the reply carry rewards of 0.

Clips carry the environment's real time (``fps``: steps per simulated second); the page plays them
at it by default, and the clips of one item that belong together (a comparison's two, the
behaviours to choose among and the original) on one clock.

Every segment that replays and is plausible goes into the world's k-means buffer, as the oracle
does, and into the server's own pieces of behaviour that members are drawn from.
"""

from __future__ import annotations

import abc
import zlib
from typing import Any, Protocol

import numpy as np

from ground_truth.clusters import ClusterModel
from ground_truth.world import World
from labelling_server.board import BoardError, Task
from labelling_server.play import PlaySession
from protocol import (
    ComparisonReply,
    Correction,
    CorrectionReply,
    DemonstrationReply,
    Description,
    DescriptionReply,
    DescriptivePreference,
    DescriptivePreferenceReply,
    FeedbackType,
    Preference,
    RatingReply,
    Reply,
    Segment,
    SimState,
)
from simulation.simulators import Rollout

Prepared = tuple[list[dict[str, Any]], list[dict[str, Any]]]
"""Per item: what the page shows, and what only the server keeps (models, rollouts, start states)."""


class Desk(Protocol):
    """What views need of the labelling server: its world, its renders and its keyboard drives."""

    world: World
    answerer_id: str
    discrete: bool
    actions: list[dict[str, object]]

    def clip(self, start: SimState, actions: np.ndarray) -> dict[str, Any]: ...

    def region(self, segment: Segment, assignments: np.ndarray, model: ClusterModel) -> dict[str, Any]: ...

    def behaviours(self, starts: list[SimState], horizon: int, seed: int) -> list[list[tuple[str, Rollout]]]: ...

    def candidates(
        self, labelled: list[tuple[str, Rollout]], seed: str
    ) -> tuple[list[dict[str, Any]], list[Rollout]]: ...

    def remember(self, segments: list[Segment]) -> None: ...

    def open_drive(self, task_id: str, index: int) -> PlaySession | None: ...


class View(abc.ABC):
    """One feedback type as people answer it."""

    @abc.abstractmethod
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        """Check the query like the oracle does (``ItemError`` for an item that does not replay or
        restore) and start rendering."""

    @abc.abstractmethod
    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        """One item's answer as the page sent it (never None), checked; ``BoardError`` if invalid."""

    @abc.abstractmethod
    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        """The reply of the checked answers (None: a skipped item)."""


def _integer(value: object, low: int, high: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and low <= value <= high


def _observe(desk: Desk, segments: list[Segment], rewards: list[np.ndarray]) -> None:
    """Let the world's buffer, and the pieces members are drawn from, follow the plausible segments."""
    keep = desk.world.plausible(segments, rewards)
    plausible = [s for s, k in zip(segments, keep, strict=True) if k]
    desk.world.observe(plausible, [r for r, k in zip(rewards, keep, strict=True) if k])
    desk.remember(plausible)


def _preference(value: object) -> str:
    if value not in ("first", "second", "equal"):
        raise BoardError(400, f"answer first, second or equal, got {value!r}")
    return str(value)


class RatingView(View):
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        segments = list(query.segments)
        _observe(desk, segments, desk.world.replay(segments))
        return [desk.clip(s.start, s.actions) for s in segments], [{} for _ in segments]

    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        if not _integer(value, 1, 10):
            raise BoardError(400, f"a rating is an integer from 1 to 10, got {value!r}")
        return value

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        return RatingReply(query.query_id, desk.answerer_id, ratings=tuple(values))


class ComparisonView(View):
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        segments = [s for pair in query.pairs for s in pair]
        rewards = desk.world.replay_pairs(segments)
        views = [
            {"first": desk.clip(a.start, a.actions), "second": desk.clip(b.start, b.actions)} for a, b in query.pairs
        ]
        _observe(desk, segments, rewards)
        return views, [{} for _ in query.pairs]

    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        return _preference(value)

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        preferences = tuple(None if v is None else Preference(v) for v in values)
        return ComparisonReply(query.query_id, desk.answerer_id, preferences=preferences)


class DescriptionView(View):
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        world = desk.world
        segments = list(query.segments)
        rewards = world.replay(segments)
        model = world.cluster_model
        for segment in segments:  # every segment first, then the clusters' members
            desk.clip(segment.start, segment.actions)
        views, private = [], []
        for segment in segments:
            assignments = world.assign(segment, model)
            views.append(desk.region(segment, assignments, model))
            private.append({"model": model, "assignments": assignments})
        _observe(desk, segments, rewards)  # after: a segment's own steps are not its "members elsewhere"
        return views, private

    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        scores = value.get("scores") if isinstance(value, dict) else None
        wanted = {str(c["cluster_id"]) for c in task.view[index]["clusters"]}
        if not isinstance(scores, dict) or set(scores) != wanted:
            raise BoardError(400, f"score every cluster shown ({', '.join(sorted(wanted))}) from 1 to 10")
        if not all(_integer(s, 1, 10) for s in scores.values()):
            raise BoardError(400, "each cluster's score is an integer from 1 to 10")
        return {"scores": scores}

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        described = tuple(
            None if v is None else self._described(desk, task.private[i], v) for i, v in enumerate(values)
        )
        return DescriptionReply(query.query_id, desk.answerer_id, descriptions=described)

    @staticmethod
    def _described(desk: Desk, private: dict[str, Any], value: dict[str, Any]) -> Description:
        model: ClusterModel = private["model"]
        assignments = private["assignments"]
        low, high = desk.world.cluster_reward_range(model)
        ids = np.unique(assignments)
        scores = np.array([value["scores"][str(int(c))] for c in ids], dtype=np.float64)
        return desk.world.description(model, assignments, low + (scores - 1.0) / 9.0 * (high - low))


class DescriptivePreferenceView(View):
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        world = desk.world
        segments = [s for pair in query.pairs for s in pair]
        rewards = world.replay_pairs(segments)
        model = world.cluster_model
        for segment in segments:  # both segments of every pair first, then the clusters' members
            desk.clip(segment.start, segment.actions)
        views, private = [], []
        for a, b in query.pairs:
            first, second = world.assign(a, model), world.assign(b, model)
            views.append({"first": desk.region(a, first, model), "second": desk.region(b, second, model)})
            private.append({"model": model, "first": first, "second": second})
        _observe(desk, segments, rewards)
        return views, private

    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        return _preference(value)

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        judged: list[DescriptivePreference | None] = []
        for i, value in enumerate(values):
            if value is None:
                judged.append(None)
                continue
            private = task.private[i]
            first, second = (
                desk.world.description(private["model"], a, np.zeros(len(np.unique(a))))
                for a in (private["first"], private["second"])
            )
            judged.append(DescriptivePreference(Preference(value), first, second))
        return DescriptivePreferenceReply(query.query_id, desk.answerer_id, preferences=tuple(judged))


class _ActingView(View):
    """Behaviour as the answer: driven with the keyboard (discrete actions) or chosen among rollouts."""

    may_say_none = False

    def check(self, desk: Desk, task: Task, index: int, value: Any) -> Any:
        if not isinstance(value, dict):
            raise BoardError(400, f"expected an object with choice, drive or none, got {value!r}")
        if value.get("none") is True and self.may_say_none:
            return {"none": True}
        view = task.view[index]
        if "drive" in view:
            drive = desk.open_drive(task.task_id, index)
            if value.get("drive") is not True or drive is None or drive.steps == 0:
                raise BoardError(400, "drive at least one step from the start state before submitting")
            task.private[index]["segment"] = drive.segment()
            return {"drive": True, "steps": drive.steps}
        choice = value.get("choice")
        count = len(view["candidates"])
        if not _integer(choice, 0, count - 1):
            raise BoardError(400, f"choose one of the {count} behaviours (0-{count - 1})")
        return {"choice": choice}

    @staticmethod
    def acted(private: dict[str, Any], value: dict[str, Any]) -> Segment:
        if value.get("drive"):
            segment: Segment = private["segment"]
            return segment
        rollout: Rollout = private["rollouts"][value["choice"]]
        return rollout.to_segment()

    @staticmethod
    def drives(desk: Desk, starts: list[SimState], horizons: list[int], shown: list[dict[str, Any]]) -> Prepared:
        views = [
            {**s, "drive": True, "horizon": h, "actions": desk.actions} for s, h in zip(shown, horizons, strict=True)
        ]
        return views, [{"start": start, "horizon": h} for start, h in zip(starts, horizons, strict=True)]


class DemonstrationView(_ActingView):
    def prepare(self, desk: Desk, query: Any) -> Prepared:
        starts, horizon = list(query.starts), query.horizon
        world = desk.world
        if desk.discrete:
            world.check_starts(starts)  # as the oracle's rollouts would
            no_actions = np.zeros(0, dtype=np.int64)
            return self.drives(
                desk, starts, [horizon] * len(starts), [{"start": desk.clip(s, no_actions)} for s in starts]
            )
        views, private = [], []
        no_actions = np.zeros((0, *world.info.action_shape), np.float32)
        for i, labelled in enumerate(desk.behaviours(starts, horizon, zlib.crc32(query.query_id.encode()))):
            shown, kept = desk.candidates(labelled, f"{query.query_id}/{i}")
            views.append({"start": desk.clip(starts[i], no_actions), "candidates": shown, "horizon": horizon})
            private.append({"rollouts": kept})
        return views, private

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        demonstrations = tuple(None if v is None else self.acted(task.private[i], v) for i, v in enumerate(values))
        return DemonstrationReply(query.query_id, desk.answerer_id, demonstrations=demonstrations)


class CorrectionView(_ActingView):
    may_say_none = True

    def prepare(self, desk: Desk, query: Any) -> Prepared:
        segments = list(query.segments)
        world = desk.world
        _observe(desk, segments, world.replay(segments))
        if desk.discrete:
            shown = [{"original": desk.clip(s.start, s.actions)} for s in segments]
            return self.drives(desk, [s.start for s in segments], [len(s) for s in segments], shown)
        views, private = [], []
        longest = max(len(s) for s in segments)
        starts = [s.start for s in segments]
        for i, labelled in enumerate(desk.behaviours(starts, longest, zlib.crc32(query.query_id.encode()))):
            truncated = [(label, r.truncated(len(segments[i]))) for label, r in labelled]
            shown, kept = desk.candidates(truncated, f"{query.query_id}/{i}")
            views.append({"original": desk.clip(segments[i].start, segments[i].actions), "candidates": shown})
            private.append({"rollouts": kept})
        return views, private

    def reply(self, desk: Desk, query: Any, task: Task, values: list[Any]) -> Reply:
        corrections = tuple(
            None if v is None else Correction(None if v.get("none") else self.acted(task.private[i], v))
            for i, v in enumerate(values)
        )
        return CorrectionReply(query.query_id, desk.answerer_id, corrections=corrections)


VIEWS: dict[FeedbackType, View] = {
    FeedbackType.RATING: RatingView(),
    FeedbackType.COMPARISON: ComparisonView(),
    FeedbackType.DEMONSTRATION: DemonstrationView(),
    FeedbackType.CORRECTION: CorrectionView(),
    FeedbackType.DESCRIPTION: DescriptionView(),
    FeedbackType.DESCRIPTIVE_PREFERENCE: DescriptivePreferenceView(),
}
"""How people answer each feedback type on the page."""
