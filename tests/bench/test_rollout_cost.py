"""The rollout cost plays a finished run's policy through its training environments and splits the CPU time; it
scores with the run's reward models where it has them, and refuses what is not a learner run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from bench.learning.rollout_cost import main, rollout_cost
from learner_client.messages import save_model_message
from tests.support.rewards import hopper_models


def test_a_true_reward_run_costs_its_policy_and_environments_only(trained_run: Path) -> None:
    n_envs = json.loads((trained_run / "config.json").read_text())["n_envs"]
    cost = rollout_cost(trained_run, steps=100 * n_envs - 1)
    assert cost.steps == 100 * n_envs  # whole steps of all the run's environments
    assert cost.policy_s > 0 and cost.env_s > 0 and cost.reward_s == 0
    assert cost.episodes >= 1 and cost.segments >= 1  # a barely trained Hopper-v5 falls within tens of steps
    assert cost.per_kstep(cost.env_s) == pytest.approx(10 / n_envs * cost.env_s)


def test_a_learned_run_also_pays_the_reward_s_scoring(trained_run: Path, tmp_path: Path) -> None:
    learned = tmp_path / "learned"
    shutil.copytree(trained_run, learned)
    save_model_message(hopper_models(), learned / "reward_models.npz")
    cost = rollout_cost(learned, steps=400)
    assert 0 < cost.reward_s < cost.env_s


def test_the_command_prints_a_row_per_run_and_refuses_a_directory_that_is_no_run(
    trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(trained_run), "--steps", "200"]) == 0
    assert f"| {trained_run} |" in capsys.readouterr().out
    assert main([str(tmp_path), "--steps", "200"]) == 2
    assert "agent.zip does not exist" in capsys.readouterr().err
