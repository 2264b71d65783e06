"""highway-env: exact restore by reset seed and action history, and the oracle on discrete actions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ground_truth.config import WorldConfig
from oracle_server.ask import one_query_per_type
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from protocol import Backend, ComparisonReply, ErrorCode, RatingReply, Segment, SimState
from protocol.errors import AnswerError
from simulation.registry import HIGHWAY_ENV_IDS
from simulation.segments import random_segments
from simulation.simulators import (
    ActionOutOfRange,
    HighwaySimulator,
    ReplayMismatch,
    RestoreError,
    make_simulator,
    replay,
)

ENV = "highway-fast-v0"


def _record(sim: HighwaySimulator, seed: int, prefix: int, length: int) -> tuple[Segment, list[float]]:
    sim.action_space.seed(seed)
    obs = sim.reset(seed=seed)
    for _ in range(prefix):
        obs, _, terminated, truncated = sim.step(np.int64(sim.action_space.sample()))
        assert not (terminated or truncated), "pick a seed whose episode outlives the prefix"
    start, observations, actions, rewards = sim.snapshot(), [], [], []
    for _ in range(length):
        action = np.int64(sim.action_space.sample())
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated = sim.step(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    return Segment(np.stack(observations), np.array(actions, dtype=np.int64), start), rewards


@pytest.mark.slow
@pytest.mark.parametrize("env_id", HIGHWAY_ENV_IDS)
def test_restore_replays_bit_exactly(env_id: str) -> None:
    recorder = make_simulator(env_id)
    assert isinstance(recorder, HighwaySimulator)
    segment, rewards = _record(recorder, seed=7, prefix=3, length=5)
    assert segment.start.backend is Backend.HIGHWAY and segment.start.elapsed_steps == 3
    fresh = make_simulator(env_id)  # another process would hold another env: a fresh one here
    assert replay(fresh, segment, rtol=0.0, atol=0.0).tolist() == rewards
    # The second restore comes from the cache of deep copies and is exact too.
    assert replay(fresh, segment, rtol=0.0, atol=0.0).tolist() == rewards


def test_restore_refuses_bad_histories() -> None:
    sim = make_simulator(ENV)
    with pytest.raises(RestoreError, match="elapsed_steps is 3"):
        sim.restore(SimState(Backend.HIGHWAY, elapsed_steps=3, reset_seed=1, action_history=np.array([1, 1])))
    with pytest.raises(RestoreError, match="outside Discrete"):
        sim.restore(SimState(Backend.HIGHWAY, elapsed_steps=1, reset_seed=1, action_history=np.array([9])))
    with pytest.raises(RestoreError, match="restores backend 'highway'"):
        sim.restore(SimState(Backend.MUJOCO, elapsed_steps=0, physics=np.zeros(3)))


def test_replay_refuses_continuous_or_foreign_actions() -> None:
    sim = make_simulator(ENV)
    assert isinstance(sim, HighwaySimulator)
    segment, _ = _record(sim, seed=7, prefix=0, length=3)
    continuous = Segment(segment.observations, np.zeros((len(segment), 1), np.float32), segment.start)
    with pytest.raises(ReplayMismatch, match="takes Discrete"):
        replay(sim, continuous, rtol=0.0, atol=0.0)
    foreign = Segment(segment.observations, np.full(len(segment), 7, np.int64), segment.start)
    with pytest.raises(ActionOutOfRange, match="action 0 is 7; Discrete"):
        replay(sim, foreign, rtol=0.0, atol=0.0)


@pytest.mark.slow
def test_the_oracle_answers_discrete_segments_without_experts(tmp_path: Path) -> None:
    config = OracleConfig(WorldConfig(
        env_id=ENV, expert_dir=None, state_dir=tmp_path, n_workers=0, calibration_steps=150, calibration_segments=10,
        n_clusters=20,
    ))
    oracle = Oracle.create(config, "oracle-highway")
    try:
        segments = random_segments(ENV, 2, 6, seed=0)
        rating, comparison, demonstration, *_ = one_query_per_type(ENV, segments, "hw")
        ratings = oracle.answer(rating)
        assert isinstance(ratings, RatingReply) and all(r is not None and 1 <= r <= 10 for r in ratings.ratings)
        assert isinstance(oracle.answer(comparison), ComparisonReply)
        with pytest.raises(AnswerError) as refused:
            oracle.answer(demonstration)
        assert refused.value.code is ErrorCode.NO_EXPERT_AVAILABLE
    finally:
        oracle.close()
