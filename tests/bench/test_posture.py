"""The posture replay plays evaluation's own episodes of a trained run, and refuses what is not a
learner run and environments it has no indices for."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.learning.posture import POSTURE_INDEX, main, replay
from learner_client.agent.evaluation import SavedPolicy, evaluate_run
from tests.support import TEST_ENV
from tests.support.learners import run_learner


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("posture") / "run"
    run_learner(run_dir, "--reward", "true", "--timesteps", "1024")
    return run_dir


def test_the_replay_plays_the_evaluations_episodes(trained_run: Path) -> None:
    evaluation = evaluate_run(trained_run, episodes=2)
    rows = replay(trained_run, episodes=2, deterministic=True)
    assert [row["return"] for row in rows] == pytest.approx(list(evaluation.returns))
    for row in rows:
        assert 0.0 <= row["flipped"] <= 1.0 and 0.0 <= row["angle_mean"] <= row["angle_max"]
        assert np.isfinite([row["speed_first_half"], row["speed_second_half"]]).all()


def test_the_posture_columns_read_the_torso_pitch_and_the_forward_speed(trained_run: Path) -> None:
    with SavedPolicy(trained_run) as policy:
        played = policy.play(0)
    angle_at, speed_at = POSTURE_INDEX[TEST_ENV.split("-")[0]]
    rows = replay(trained_run, episodes=1, deterministic=True)
    assert rows[0]["angle_max"] == pytest.approx(np.abs(played.observations[:, angle_at]).max())
    # Hopper-v5's observation: qpos[1:] (z, pitch, 3 joints) then qvel (x velocity first, at index 5).
    assert (angle_at, speed_at) == (1, 5) and played.observations.shape[1] == 11


def test_a_directory_without_an_agent_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--run-dir", str(tmp_path)]) == 2
    assert "holds no agent.zip" in capsys.readouterr().err


def test_an_environment_without_posture_indices_is_named(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"env_id": "Swimmer-v5", "algorithm": "ppo"}))
    with pytest.raises(ValueError, match="no posture indices for Swimmer-v5"):
        replay(tmp_path, episodes=1, deterministic=True)
