"""The query planner over a real dispatcher and Zenoh, against a scripted answerer that serves
ratings only: it never asks a type nobody serves, never asks about a segment twice, and waits for
fresh behaviour instead."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

import protocol as p
from learner_client.config import FeedbackSchedule, TypePhase
from learner_client.feedback.dispatcher import QueryDispatcher
from learner_client.feedback.planner import QueryPlanner
from learner_client.feedback.records import FeedbackStore
from learner_client.feedback.selection import (
    PROGRESS_FLOOR,
    ProgressReference,
    SegmentChoice,
    TypeChoice,
    TypeChooser,
    UncertaintyProgress,
    type_uncertainties,
)
from learner_client.reward.joint import JointReward
from learner_client.segments import RecordedSegment, SegmentPool
from tests.support.answerers import FAST, Answers, ScriptedAnswerer, wait_until
from tests.support.rewards import exact_joint_reward, linear_snapshot


def recorded(seed: int) -> RecordedSegment:
    rng = np.random.default_rng(seed)
    start = p.SimState(p.Backend.MUJOCO, elapsed_steps=0, physics=rng.normal(size=30))
    segment = p.Segment(rng.normal(size=(5, 11)), rng.normal(size=(5, 3)), start)
    return RecordedSegment(segment, np.zeros(5), episode_step=0)


def pool_of(n: int) -> SegmentPool:
    """A pool of ``n`` recorded segments, none held out."""
    pool = SegmentPool(holdout_every=0)
    for seed in range(n):
        pool.add(recorded(seed))
    return pool


def top_rating_answerer(session: zenoh.Session) -> ScriptedAnswerer:
    """Serves ratings only, rating every segment 5."""
    return ScriptedAnswerer(session, lambda q, _: p.RatingReply(q.query_id, "scripted", ratings=(5,) * len(q.segments)))


def random_segment_planner(
    pool: SegmentPool,
    schedule: FeedbackSchedule,
    chooser: TypeChooser,
    dispatcher: QueryDispatcher,
    phases: tuple[TypePhase, ...] = (),
) -> QueryPlanner:
    """A planner for Hopper-v5 asking about random segments, 4 items a query, at most 8 in flight."""
    return QueryPlanner("Hopper-v5", pool, schedule, chooser, SegmentChoice.RANDOM, items_per_query=4, max_in_flight=8,
                        dispatcher=dispatcher, joint_reward=JointReward(), phases=phases)  # fmt: skip


def test_only_served_types_and_never_the_same_segment_twice(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, answerer_session = sessions
    answerer = top_rating_answerer(answerer_session)
    store = FeedbackStore(tmp_path / "f.sqlite")
    answers = Answers()
    dispatcher = QueryDispatcher(learner, "Hopper-v5", store, answers, config=FAST)
    pool = pool_of(12)
    planner = random_segment_planner(
        pool,
        FeedbackSchedule(budget=40, total_timesteps=1000, initial_fraction=1.0),
        TypeChooser(tuple(p.FeedbackType), TypeChoice.UNCERTAINTY),  # all six asked for, one served
        dispatcher,
    )
    try:
        wait_until(lambda: p.FeedbackType.RATING in dispatcher.served_types())
        assert planner.plan(step=0) == 3  # 12 fresh segments: three queries of 4, then it waits
        assert planner.plan(step=0) == 0
        assert planner.asked_per_type[p.FeedbackType.RATING] == 12
        assert sum(planner.asked_per_type.values()) == 12  # no other type: nobody serves them
        planned = planner.take_planned()  # each query's type choice, for the run's log
        assert [(q.step, q.items, q.decision.chosen) for q in planned] == [(0, 4, p.FeedbackType.RATING)] * 3
        assert planned[0].decision.reason == "untrained first" and set(planned[0].decision.uncertainties) == {
            p.FeedbackType.RATING
        }  # the only type served is the only one weighed
        assert planner.take_planned() == [] and planner.chosen_per_type[p.FeedbackType.RATING] == 3
        for seed in range(12, 16):  # fresh behaviour: one more query
            pool.add(recorded(seed))
        assert planner.plan(step=5) == 1
        assert [q.step for q in planner.take_planned()] == [5]
        wait_until(lambda: len(answers.got) == 4 and dispatcher.pending() == 0)
        asked = [s.observations.tobytes() for q, _ in answers.got for s in q.segments]  # type: ignore[attr-defined]
        assert len(asked) == len(set(asked)) == 16
        assert {q.feedback_type for q, _ in answers.got} == {p.FeedbackType.RATING}
        assert planner.asked_items() == 16
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def test_nothing_is_asked_while_no_answerer_serves_a_type(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, _ = sessions
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, "Hopper-v5", store, Answers(), config=FAST)
    pool = pool_of(8)
    planner = random_segment_planner(
        pool,
        FeedbackSchedule(budget=8, total_timesteps=1000, initial_fraction=1.0),
        TypeChooser((p.FeedbackType.RATING,), TypeChoice.ROUND_ROBIN),
        dispatcher,
    )
    try:
        started = time.monotonic()
        assert planner.plan(step=0) == 0  # no doomed queries: they would fail and be asked again
        assert time.monotonic() - started < 5.0
        assert store.counts() == {}
    finally:
        dispatcher.close()
        store.close()


def test_a_phase_asks_only_its_types_from_its_fraction_of_the_run_on(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, answerer_session = sessions
    answerer = top_rating_answerer(answerer_session)
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, "Hopper-v5", store, Answers(), config=FAST)
    pool = pool_of(16)
    types = (p.FeedbackType.RATING, p.FeedbackType.COMPARISON)
    planner = random_segment_planner(
        pool,
        FeedbackSchedule(budget=16, total_timesteps=1000, initial_fraction=0.5),
        TypeChooser(types, TypeChoice.ROUND_ROBIN),
        dispatcher,
        phases=(TypePhase(0.5, (p.FeedbackType.COMPARISON,)), TypePhase(0.8, types)),
    )
    try:
        comparisons = (p.FeedbackType.COMPARISON,)
        assert [planner.allowed_types(s) for s in (0, 499, 500, 799, 800)] == [types, types, *[comparisons] * 2, types]
        wait_until(lambda: p.FeedbackType.RATING in dispatcher.served_types())
        assert planner.plan(step=0) == 2  # before the first phase: ratings, the one type served
        assert planner.plan(step=600) == 0  # comparisons only now, and nobody serves them
        assert planner.plan(step=900) == 2  # both again: ratings up to the schedule's 15 by then (4 + 3)
        assert planner.asked_per_type == {p.FeedbackType.RATING: 15, p.FeedbackType.COMPARISON: 0}
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def test_the_planner_weighs_each_type_by_its_progress_on_its_references_segments(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    """``--type-progress``: the planner hands the chooser each type's ``UncertaintyProgress`` factor,
    which the run's log shows in the type's weight."""
    learner, answerer_session = sessions
    answerer = top_rating_answerer(answerer_session)
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, "Hopper-v5", store, Answers(), config=FAST)
    pool = pool_of(16)
    rating = p.FeedbackType.RATING
    weights = np.zeros((4, 14))
    weights[:, 0] = [0.5, 1.5, 0.5, 1.5]  # the masks disagree, and go on disagreeing: no progress
    joint = exact_joint_reward(linear_snapshot({rating: weights}, obs_dim=11, action_dim=3))
    progress = UncertaintyProgress()
    segments = pool.snapshot()
    flat = type_uncertainties(joint, segments, (rating,))[rating]
    progress.references[rating] = [ProgressReference.of(rating, 8, flat, segments)]
    planner = QueryPlanner("Hopper-v5", pool, FeedbackSchedule(budget=48, total_timesteps=1000, initial_fraction=1.0),
                           TypeChooser((rating,), TypeChoice.UNCERTAINTY), SegmentChoice.RANDOM, items_per_query=4,
                           max_in_flight=8, dispatcher=dispatcher, joint_reward=joint, already_asked=40,
                           progress=progress)  # fmt: skip
    planner.asked_per_type[rating] = 40  # as a resumed run counts its earlier items: 8 left of its budget
    try:
        wait_until(lambda: rating in dispatcher.served_types())
        assert planner.plan(step=0) == 2
        decisions = [q.decision for q in planner.take_planned()]
        assert [d.reason for d in decisions] == ["highest score"] * 2
        assert decisions[0].weights[rating] == pytest.approx(PROGRESS_FLOOR)
    finally:
        dispatcher.close()
        answerer.close()
        store.close()
