"""The posture replay plays evaluation's own episodes of a trained run, and refuses what is not a
learner run and environments it has no indices for."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bench.learning.posture import POSTURE_INDEX, learned_reward, main, replay
from learner_client.agent.evaluation import SavedPolicy, evaluate_run
from learner_client.messages import EncoderSpec, save_model_message, snapshot_from
from learner_client.reward.joint import JointReward
from tests.support import TEST_ENV
from tests.support.rewards import hopper_models


def test_the_replay_plays_the_evaluations_episodes(trained_run: Path) -> None:
    evaluation = evaluate_run(trained_run, episodes=2)
    rows = replay(trained_run, episodes=2, deterministic=True)
    assert [row["return"] for row in rows] == pytest.approx(list(evaluation.returns))
    assert [row["steps"] for row in rows] == list(evaluation.lengths)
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


@pytest.mark.parametrize("reward_clip", [False, True], ids=["unclipped", "clipped"])
@pytest.mark.parametrize(("standardised_from", "below"), [(-100.0, 0.0), (100.0, 1.0)])
def test_the_learned_reward_pays_each_step_as_training_did_and_counts_the_clip(
    trained_run: Path, tmp_path: Path, standardised_from: float, below: float, reward_clip: bool
) -> None:
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    message = hopper_models(standardised_from)
    save_model_message(message, run_dir / "reward_models.npz")
    config = json.loads((run_dir / "config.json").read_text())
    config["reward_clip"] = reward_clip  # as the run was trained
    (run_dir / "config.json").write_text(json.dumps(config))
    rows = replay(run_dir, episodes=1, deterministic=True, learned=learned_reward(run_dir))
    assert rows[0]["below_clip"] == below and config["reward_shift"] == 2.0
    with SavedPolicy(run_dir) as policy:
        played = policy.play(0)
    trained = JointReward(config["combination"], config["reward_shift"], config["gate_by_validation"],
                          config["gate_power"], reward_clip)  # fmt: skip
    trained.publish_with_stats(snapshot_from(message, EncoderSpec((11,), 3, None)), message.stats_mean,
                               message.stats_var, message.stats_count)  # fmt: skip
    paid = trained(played.observations, played.actions, update=False)
    half = played.length // 2
    assert rows[0]["learned_first_half"] == pytest.approx(float(paid[:half].mean()), rel=1e-5)
    assert rows[0]["learned_second_half"] == pytest.approx(float(paid[half:].mean()), rel=1e-5)
    if not below:
        assert (paid > 0).all()
    else:  # every step far below -2 std: the clip pays 0, unclipped each pays its own (negative) score
        assert (paid == 0).all() if reward_clip else (paid < 0).all() and len(np.unique(paid)) > 1


def test_a_true_reward_run_has_no_learned_reward_to_score(
    trained_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(FileNotFoundError, match="no learned reward to score"):
        learned_reward(trained_run)
    assert main(["--run-dir", str(trained_run), "--reward"]) == 2
    assert "holds no reward_models.npz" in capsys.readouterr().err


def test_a_directory_without_an_agent_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--run-dir", str(tmp_path)]) == 2
    assert "holds no agent.zip" in capsys.readouterr().err


def test_an_environment_without_posture_indices_is_named(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"env_id": "Swimmer-v5", "algorithm": "ppo"}))
    with pytest.raises(ValueError, match="no posture indices for Swimmer-v5"):
        replay(tmp_path, episodes=1, deterministic=True)


def test_a_stochastic_episode_replays(trained_run: Path) -> None:
    with SavedPolicy(trained_run) as policy:
        first, again, other = (policy.play(episode, deterministic=False) for episode in (1, 1, 2))
    np.testing.assert_array_equal(first.actions, again.actions)
    assert first.true_return == again.true_return
    assert not np.array_equal(first.actions[:5], other.actions[:5])
