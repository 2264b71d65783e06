"""The feedback process's own state, driven message by message: its child object, built in this process over a
real store, Zenoh session, simulator and segments."""

from __future__ import annotations

import queue
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from learner_client.agent.envs import RecordingEnv
from learner_client.config import LearnerConfig
from learner_client.feedback.process import _Child
from learner_client.messages import EncoderSpec, NewSegment, StepReached, Stop
from learner_client.segments import RecordedSegment
from network.zenoh_config import free_port
from protocol import ComparisonQuery
from tests.support import TEST_ENV


def hopper_segments(steps: int = 400, seed: int = 0) -> list[RecordedSegment]:
    """Segments of random behaviour on the test environment (Hopper-v5 falls within tens of steps)."""
    segments: list[RecordedSegment] = []
    env = RecordingEnv(TEST_ENV, segment_length=10, sink=segments.append, seed=seed, min_length=2)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        *_, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        if terminated or truncated:
            env.reset()
    env.close()
    return segments


def make_child(run_dir: Path) -> _Child:
    config = LearnerConfig(env_id=TEST_ENV, run_dir=run_dir, listen=(f"tcp/127.0.0.1:{free_port()}",),
                           learn_shift=True)  # fmt: skip
    run_dir.mkdir(parents=True, exist_ok=True)
    return _Child(config, EncoderSpec((11,), 3, None), queue.Queue())


@pytest.fixture
def child(tmp_path: Path) -> Iterator[_Child]:
    made = make_child(tmp_path / "run")
    yield made
    made.session.close()
    made.store.close()


def test_a_segment_that_ends_its_episode_by_termination_lets_the_learnt_shift_be_fitted(child: _Child) -> None:
    segments = hopper_segments()
    running = [s for s in segments if not s.terminated]
    fallen = [s for s in segments if s.terminated]
    assert running and fallen
    assert not child.trainer.terminations_seen
    for segment in running:
        assert child.take(NewSegment(segment))
    assert not child.trainer.terminations_seen and child.pool.recorded == len(running)
    assert child.take(NewSegment(fallen[0])) and child.trainer.terminations_seen
    assert child.take(StepReached(100)) and child.take(None)
    assert not child.take(Stop())


def test_a_resumed_child_knows_from_its_store_that_the_agent_has_fallen(tmp_path: Path) -> None:
    fallen = next(s for s in hopper_segments() if s.terminated)
    first = make_child(tmp_path / "run")
    assert not first.trainer.terminations_seen
    first.store.add_recordings(ComparisonQuery("c", TEST_ENV, ((fallen.segment, fallen.segment),)),
                               [(fallen, fallen)])  # fmt: skip
    first.session.close()
    first.store.close()
    resumed = make_child(tmp_path / "run")
    try:
        assert resumed.trainer.terminations_seen
    finally:
        resumed.session.close()
        resumed.store.close()
