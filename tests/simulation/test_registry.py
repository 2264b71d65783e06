"""The environment registry: the paper's ten built in, a user's own MuJoCo environment served as
``module:Class`` without editing the project, unknown ids refused in one line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground_truth.config import WorldConfig
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from protocol import Backend, ComparisonQuery, DescriptionQuery, RatingQuery, RatingReply
from simulation.registry import ENV_IDS, UnknownEnvironment, spec_of
from simulation.segments import random_segments
from simulation.simulators import make_simulator, replay

TOY = "tests.support.toy_env:SlidingBall"


def test_the_paper_environments_are_built_in_with_their_facts() -> None:
    assert len(ENV_IDS) == 10
    assert spec_of("Hopper-v5").backend is Backend.MUJOCO and "Hop forward" in spec_of("Hopper-v5").goal
    assert spec_of("merge-v0").backend is Backend.HIGHWAY
    assert spec_of("sweep-into-v3").backend is Backend.METAWORLD and spec_of("sweep-into-v3").success_key


def test_an_unknown_id_is_one_clear_error() -> None:
    with pytest.raises(UnknownEnvironment, match="unknown environment 'Nope-v0'; known: HalfCheetah-v5"):
        spec_of("Nope-v0")
    with pytest.raises(UnknownEnvironment, match="cannot import 'no_such_module'"):
        spec_of("no_such_module:Env")
    with pytest.raises(UnknownEnvironment, match="not a gymnasium MujocoEnv class"):
        spec_of("tests.support.toy_env:XML")


@pytest.mark.parametrize("command", ["oracle_server.cli", "learner_client.cli"])
def test_the_commands_refuse_an_unknown_id_with_exit_2_and_one_line(command: str, tmp_path: Path) -> None:
    extra = "--no-experts" if command.startswith("oracle") else "--reward=true"
    result = subprocess.run([sys.executable, "-m", command, "--env", "Nope-v0", extra], capture_output=True, text=True,
                            timeout=120, cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "unknown environment 'Nope-v0'" in result.stderr


def test_a_users_mujoco_class_restores_exactly_and_replays() -> None:
    spec = spec_of(TOY)
    assert spec.backend is Backend.MUJOCO and "Push the ball" in spec.goal
    sim = make_simulator(TOY)
    try:
        segments = random_segments(TOY, 3, 20, seed=0)
        rewards = [replay(sim, s, rtol=1e-9, atol=1e-9) for s in segments]
        assert all(len(r) == len(s) for r, s in zip(rewards, segments, strict=True))
        assert np.isfinite(np.concatenate(rewards)).all()
    finally:
        sim.close()


def test_the_oracle_serves_ratings_comparisons_and_descriptions_of_a_users_environment(tmp_path: Path) -> None:
    world = WorldConfig(env_id=TOY, expert_dir=None, state_dir=tmp_path, n_workers=0, calibration_steps=300,
                        calibration_segments=10, n_clusters=10, segment_length=20)  # fmt: skip
    oracle = Oracle.create(OracleConfig(world), "toy-oracle")
    try:
        a, b = random_segments(TOY, 2, 20, seed=3)
        rating = oracle.answer(RatingQuery("toy-r", TOY, (a, b)))
        assert isinstance(rating, RatingReply) and all(r is not None and 1 <= r <= 10 for r in rating.ratings)
        comparison = oracle.answer(ComparisonQuery("toy-c", TOY, ((a, b),)))
        assert comparison.preferences[0] is not None  # type: ignore[union-attr]
        description = oracle.answer(DescriptionQuery("toy-d", TOY, (a,)))
        assert description.descriptions[0] is not None  # type: ignore[union-attr]
        assert {"rating", "comparison", "description"} <= {t.value for t in oracle.feedback_types}
    finally:
        oracle.close()
