"""The segments of the labelled queries: every segment a query asked about and every behaviour a
reply showed, one row each, with its true rewards and the observation after it where they are known.

The learner records both for its agent's segments while it trains (``FeedbackStore.recordings``);
what it did not record (an answerer's behaviour, a run from before recordings) is replayed here
from the segment's start state in the environment's exact-restore simulator: behaviour that replays
(within the oracle's own tolerance) gets the rewards of its replay; one that does not (a noisy
demonstration: its observations and actions were perturbed after the rollout) gets none.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import pyarrow as pa

from learner_client.dataset.columns import Column, action_type, ndim_of, nested, start_columns, table
from learner_client.feedback.records import Answered, Recording, RecordingKey
from protocol import Correction, FeedbackType, Segment
from protocol.kinds import answered_items, asked_items
from simulation.segments import discounted_return
from simulation.simulators import Simulator, check_actions

REPLAY_RTOL = REPLAY_ATOL = 1e-5
"""The oracle's own replay tolerance (``WorldConfig.replay_rtol``, ``replay_atol``)."""


class Role(StrEnum):
    """Where in its query or reply a segment is."""

    SEGMENT = "segment"
    """The one segment an item asks about (ratings, corrections, descriptions)."""
    FIRST = "first"
    SECOND = "second"
    """The two segments of a pair (comparisons, descriptive preferences)."""
    DEMONSTRATION = "demonstration"
    CORRECTION = "correction"
    """Behaviour a reply shows."""


class Source(StrEnum):
    """Whose behaviour a segment is."""

    AGENT = "agent"
    """The learner's agent (in a query)."""
    ANSWERER = "answerer"
    """The answerer's (in a reply): the oracle's best expert rollout, random behaviour where its
    simulated teacher made a mistake, or a person's."""


class TrueSource(StrEnum):
    """Where a segment's true rewards come from."""

    RECORDED = "recorded"
    """The environment's rewards as the learner's agent took the steps."""
    REPLAYED = "replayed"
    """A replay of its actions from its start state, whose observations matched it."""
    DOES_NOT_REPLAY = "does_not_replay"
    """Its replay left its observations (or could not start): no true rewards."""


def segment_id(query_id: str, item: int, role: Role) -> str:
    """``<query id>/<item>/<role>``: unique in a run (a query id has no ``/``)."""
    return f"{query_id}/{item}/{role.value}"


@dataclass(frozen=True)
class Outcome:
    """What a segment led to: its true rewards and where it ended (None: not known)."""

    true_rewards: np.ndarray | None
    next_observation: np.ndarray | None
    terminated: bool | None
    truncated: bool | None
    source: TrueSource | None
    episode_step: int | None = None


UNKNOWN = Outcome(None, None, None, None, None)


@dataclass(frozen=True)
class SegmentRow:
    """One segment of the export, with where it is and what it led to."""

    segment_id: str
    query_id: str
    item: int
    role: Role
    feedback_type: FeedbackType
    source: Source
    answerer: str
    segment: Segment
    outcome: Outcome


class Replayer:
    """Replays segments in ``sim`` from their start states.

    Args:
        sim: the environment's exact-restore simulator (``simulation.simulators.make_simulator``).
        rtol, atol: how close each observation must come to the segment's.
    """

    def __init__(self, sim: Simulator, rtol: float = REPLAY_RTOL, atol: float = REPLAY_ATOL) -> None:
        self.sim, self.rtol, self.atol = sim, rtol, atol

    def __call__(self, segment: Segment) -> Outcome:
        try:
            obs = self.sim.restore(segment.start)
            check_actions(self.sim.action_space, segment.actions)
        except ValueError:  # RestoreError, ActionOutOfRange: not this environment's state or actions
            return Outcome(None, None, None, None, TrueSource.DOES_NOT_REPLAY)
        rewards = np.empty(len(segment), dtype=np.float64)
        terminated = truncated = False
        for t, action in enumerate(segment.actions):
            expected = segment.observations[t]
            ended_early = t > 0 and (terminated or truncated)
            if ended_early or obs.shape != expected.shape or not np.allclose(obs, expected, self.rtol, self.atol):
                return Outcome(None, None, None, None, TrueSource.DOES_NOT_REPLAY)
            obs, rewards[t], terminated, truncated = self.sim.step(action)
        return Outcome(rewards, obs, terminated, truncated, TrueSource.REPLAYED)


def segment_rows(
    answers: Iterable[Answered], recordings: dict[RecordingKey, Recording], replayer: Replayer | None
) -> list[SegmentRow]:
    """Every segment of the answered queries (asked, then shown, item by item), with its outcome:
    recorded where the learner recorded it, else replayed (``replayer`` None: unknown)."""
    rows = []
    for answered in answers:
        query, reply = answered.query, answered.reply
        for item, role, segment in _placed(answered):
            source = Source.AGENT if role in (Role.SEGMENT, Role.FIRST, Role.SECOND) else Source.ANSWERER
            recording = recordings.get((query.query_id, item, int(role is Role.SECOND)))
            if recording is not None and source is Source.AGENT:
                outcome = _recorded(recording)
            else:
                outcome = UNKNOWN if replayer is None else replayer(segment)
            row = SegmentRow(segment_id(query.query_id, item, role), query.query_id, item, role, query.feedback_type,
                             source, reply.answerer, segment, outcome)  # fmt: skip
            rows.append(row)
    return rows


def _placed(answered: Answered) -> Iterator[tuple[int, Role, Segment]]:
    """(item, role, segment) of the segments a query asks about, then of those its reply shows."""
    for item, asked in enumerate(asked_items(answered.query)):  # a demonstration's start states: none
        if isinstance(asked, Segment):
            yield item, Role.SEGMENT, asked
        elif isinstance(asked, tuple):
            first, second = asked
            yield item, Role.FIRST, first
            yield item, Role.SECOND, second
    for item, answer in enumerate(answered_items(answered.reply)):
        if isinstance(answer, Segment):
            yield item, Role.DEMONSTRATION, answer
        elif isinstance(answer, Correction) and answer.segment is not None:
            yield item, Role.CORRECTION, answer.segment


def _recorded(recording: Recording) -> Outcome:
    return Outcome(
        recording.true_rewards,
        recording.next_observation,
        recording.terminated,
        recording.truncated,
        TrueSource.RECORDED,
        recording.episode_step,
    )


def segments_table(rows: list[SegmentRow], gamma: float) -> pa.Table:
    """``segments.parquet``: one row per segment; ``gamma`` discounts its true return."""
    segments = [r.segment for r in rows]
    outcomes = [r.outcome for r in rows]
    observations = [s.observations for s in segments]
    obs_ndim = ndim_of(observations, 2)
    act_ndim, act_type = action_type([s.actions for s in segments])
    rewards = [o.true_rewards for o in outcomes]

    def strings(values: Iterable[object]) -> pa.Array:
        return pa.array([str(v) for v in values], pa.string())

    def flags(values: Iterable[bool | None]) -> pa.Array:
        return pa.array(list(values), pa.bool_())

    def returns(discount: float) -> pa.Array:
        return pa.array([None if r is None else discounted_return(r, discount) for r in rewards], pa.float64())

    columns = [
        Column("segment_id", strings(r.segment_id for r in rows), "<query_id>/<item>/<role>: what label tables name"),
        Column("query_id", strings(r.query_id for r in rows), "the query it belongs to"),
        Column("item", pa.array([r.item for r in rows], pa.int64()), "the item of the query it belongs to"),
        Column(
            "role",
            strings(r.role for r in rows),
            "segment, first, second (asked about); demonstration, correction (shown)",
        ),
        Column("feedback_type", strings(r.feedback_type for r in rows), "the type of its query"),
        Column(
            "source",
            strings(r.source for r in rows),
            "agent: the learner's behaviour; answerer: the behaviour a reply showed",
        ),
        Column("answerer", strings(r.answerer for r in rows), "the answerer of its query"),
        Column("length", pa.array([len(s) for s in segments], pa.int64()), "T, its steps"),
        Column(
            "observations",
            nested(observations, obs_ndim),
            "(T, *obs_shape) raw observations; observations[t] is where actions[t] was taken",
        ),
        Column(
            "actions",
            nested([s.actions for s in segments], act_ndim, act_type),
            "(T, act_dim) continuous actions as passed to env.step, or (T,) discrete ones",
        ),
        Column(
            "next_observation",
            nested([o.next_observation for o in outcomes], obs_ndim - 1),
            "obs_shape, the observation after the last action (null: not known)",
        ),
        Column(
            "terminated",
            flags(o.terminated for o in outcomes),
            "the last step ended the episode in a terminal state (null: not known)",
        ),
        Column("truncated", flags(o.truncated for o in outcomes), "the last step hit the time limit (null: not known)"),
        *start_columns([s.start for s in segments]),
        Column(
            "episode_step",
            pa.array([o.episode_step for o in outcomes], pa.int64()),
            "the step within its episode where it starts, as the agent counted (null: not recorded)",
        ),
        Column("true_rewards", nested(rewards, 1), "(T,) the environment's reward of each step (null: not known)"),
        Column("true_return", returns(1.0), "sum of true_rewards"),
        Column("true_discounted_return", returns(gamma), "sum_t gamma^t true_rewards[t], gamma as in run.parquet"),
        Column(
            "true_source",
            pa.array([None if o.source is None else o.source.value for o in outcomes], pa.string()),
            "recorded (by the agent), replayed, does_not_replay, or null (not replayed)",
        ),
    ]
    return table("segments", columns)
