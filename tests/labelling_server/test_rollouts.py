"""The labelling server's own policy runs: checkpoints from given starts, and the calibration
policies run again from reset, cut into pieces whose start states restore."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from experts import SHIPPED_EXPERT_DIR
from experts.loading import ExpertFiles
from ground_truth.pool import GroundTruth
from labelling_server.rollouts import RolloutPool
from simulation.segments import random_segments
from simulation.simulators import make_simulator, replay
from tests.support import TEST_ENV

pytestmark = pytest.mark.slow

FILES = ExpertFiles.find(SHIPPED_EXPERT_DIR, TEST_ENV)


@pytest.fixture(scope="module")
def pool() -> Iterator[RolloutPool]:
    running = RolloutPool(TEST_ENV, preload=FILES.checkpoints[:2])
    yield running
    running.close()


def test_checkpoints_roll_out_from_each_start_and_replay_exactly(pool: RolloutPool) -> None:
    starts = [s.start for s in random_segments(TEST_ENV, 3, 5, seed=11)]
    per_policy = pool.rollouts(FILES.checkpoints[:2], starts, 30).result(timeout=300)
    assert [len(rollouts) for rollouts in per_policy] == [3, 3]
    sim = make_simulator(TEST_ENV)
    try:
        for rollouts in per_policy:
            for rollout, start in zip(rollouts, starts, strict=True):
                assert np.array_equal(rollout.start.physics, start.physics)  # type: ignore[arg-type]
                rewards = replay(sim, rollout.to_segment(), rtol=1e-9, atol=1e-9)
                assert np.allclose(rewards, rollout.rewards)
    finally:
        sim.close()
    early, later = per_policy
    assert not np.allclose(early[0].actions, later[0].actions), "two checkpoints, two behaviours"


@pytest.mark.parametrize("source", [None, FILES.checkpoints[0]], ids=["random", "checkpoint"])
def test_a_calibration_policy_runs_again_as_it_was_collected(pool: RolloutPool, source: object) -> None:
    steps, seed = 260, 5
    pieces = pool.pieces(source, steps, seed, 50, 6).result(timeout=300)  # type: ignore[arg-type]
    collected = GroundTruth(TEST_ENV, [], [], 1e-5, 1e-5).collect(source, steps, seed)  # type: ignore[arg-type]
    counted = np.concatenate([p.observations[: p.counted] for p in pieces])
    assert np.array_equal(counted, collected.observations), "the very steps the calibration set holds"
    assert sum(p.counted for p in pieces) == steps and all(p.counted <= 50 for p in pieces)
    sim = make_simulator(TEST_ENV)
    try:
        for piece in pieces:
            assert np.allclose(sim.restore(piece.start), piece.observations[0], atol=1e-9)
            assert len(piece.actions) <= piece.counted + 6, "context: 6 steps after the counted ones"
    finally:
        sim.close()
