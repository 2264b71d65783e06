"""Meta-World: exact restore of task, physics and frame stack, and the oracle on sweep-into."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from ground_truth.config import WorldConfig
from oracle_server.ask import one_query_per_type
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from protocol import (
    Backend,
    ComparisonReply,
    DescriptionReply,
    RatingQuery,
    RatingReply,
    SimState,
    decode,
    encode,
)
from simulation.registry import METAWORLD_ENV_IDS
from simulation.segments import random_segments
from simulation.simulators import MetaWorldSimulator, RestoreError, make_simulator, replay
from tests.support.recordings import record, scramble

ENV = METAWORLD_ENV_IDS[0]

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")  # Meta-World's own space warnings


@pytest.fixture(scope="module")
def sims() -> tuple[MetaWorldSimulator, MetaWorldSimulator]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        recorder, replayer = make_simulator(ENV), make_simulator(ENV)
    assert isinstance(recorder, MetaWorldSimulator) and isinstance(replayer, MetaWorldSimulator)
    return recorder, replayer


def test_restore_replays_bit_exactly_in_another_task(sims: tuple[MetaWorldSimulator, MetaWorldSimulator]) -> None:
    """The replaying simulator holds another episode of another task: restored, random actions give
    exactly the recorded observations (frame stack and goal included) and rewards."""
    recorder, replayer = sims
    tasks = set()
    for seed in range(1, 6):
        recording = record(recorder, seed=seed, warmup=3 + seed, length=25)
        start = recording.segment.start
        assert start.backend is Backend.METAWORLD and start.task is not None and start.prev_obs is not None
        tasks.add(start.task.tobytes())
        query = decode(encode(RatingQuery("q", ENV, segments=(recording.segment,))))  # as it arrives over the wire
        assert isinstance(query, RatingQuery)
        start = query.segments[0].start
        scramble(replayer, seed=100 + seed)
        first = replayer.restore(start)
        assert np.array_equal(first, recording.segment.observations[0]), f"seed {seed}: restored observation"
        observations, rewards = [first], []
        for action in recording.segment.actions:
            obs, reward, _, _ = replayer.step(action)
            observations.append(obs)
            rewards.append(reward)
        expected = [*recording.segment.observations, recording.next_observation]
        assert all(np.array_equal(a, b) for a, b in zip(observations, expected, strict=True)), f"seed {seed}"
        assert np.array_equal(np.asarray(rewards), recording.rewards), f"seed {seed}: rewards differ"
        scramble(replayer, seed=200 + seed)
        assert np.array_equal(replay(replayer, recording.segment, rtol=0.0, atol=0.0), recording.rewards)
    assert len(tasks) > 1, "every episode drew the same task: the test would not show the task is restored"


def test_resets_after_a_restore_draw_tasks_again(sims: tuple[MetaWorldSimulator, MetaWorldSimulator]) -> None:
    recorder, replayer = sims
    replayer.restore(record(recorder, seed=3, warmup=2, length=2).segment.start)
    tasks = {replayer.snapshot().task.tobytes() for _ in range(6) if replayer.reset() is not None}  # type: ignore[union-attr]
    assert len(tasks) > 1


def test_restore_refuses_states_of_the_wrong_shape(sims: tuple[MetaWorldSimulator, MetaWorldSimulator]) -> None:
    recorder, replayer = sims
    start = record(recorder, seed=4, warmup=2, length=2).segment.start
    assert start.physics is not None and start.prev_obs is not None and start.task is not None
    fields = {"physics": start.physics, "prev_obs": start.prev_obs, "path_length": 2, "task": start.task}
    for name, wrong in (("physics", start.physics[:-1]), ("prev_obs", start.prev_obs[:5]), ("task", start.task[:2])):
        state = SimState(Backend.METAWORLD, 2, **{**fields, name: wrong})  # type: ignore[arg-type]
        with pytest.raises(RestoreError, match=f"start.{name} has"):
            replayer.restore(state)
    with pytest.raises(RestoreError, match="restores backend 'metaworld'"):
        replayer.restore(SimState(Backend.MUJOCO, 0, physics=start.physics))
    with pytest.raises(RestoreError, match="time limit"):
        replayer.restore(SimState(Backend.METAWORLD, 500, **fields))  # type: ignore[arg-type]


def test_the_oracle_answers_sweep_into_without_experts(tmp_path: Path) -> None:
    config = OracleConfig(WorldConfig(
        env_id=ENV, expert_dir=None, state_dir=tmp_path, n_workers=0, calibration_steps=200, calibration_segments=10,
        n_clusters=20,
    ))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        oracle = Oracle.create(config, "oracle-metaworld")
        try:
            segments = random_segments(ENV, 2, 10, seed=0)
            rating, comparison, _, _, description, _ = one_query_per_type(ENV, segments, "mw")
            ratings = oracle.answer(rating)
            assert isinstance(ratings, RatingReply) and all(r is not None and 1 <= r <= 10 for r in ratings.ratings)
            assert isinstance(oracle.answer(comparison), ComparisonReply)
            assert isinstance(oracle.answer(description), DescriptionReply)
        finally:
            oracle.close()
