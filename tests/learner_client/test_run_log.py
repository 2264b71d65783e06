"""The run's length and log: ``--timesteps N`` takes N steps (PPO's last rollout is cut to fit),
rows every ``--log-interval`` steps with the settings as TensorBoard hparams, every type choice in
``choices.csv``, and the summary's asked-versus-training-items lines."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from learner_client.agent.algorithms import ExactLengthPPO, algorithm_class
from learner_client.agent.callback import ChoiceLog, RunLog
from learner_client.agent.run import RunSummary, hparams
from learner_client.cli import config_from
from learner_client.config import LearnerConfig
from learner_client.messages import TypeChoiceMade


def small_ppo(log_dir: Path) -> ExactLengthPPO:
    venv = DummyVecEnv([lambda: Monitor(gym.make("Pendulum-v1")) for _ in range(2)])
    model = ExactLengthPPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(log_dir), ["csv", "tensorboard"]))
    return model


def rows(log_dir: Path) -> list[dict[str, str]]:
    with (log_dir / "progress.csv").open() as f:
        return list(csv.DictReader(f))


def test_ppo_takes_exactly_the_steps_asked_and_logs_a_row_every_interval(tmp_path: Path) -> None:
    model = small_ppo(tmp_path)
    run_log = RunLog(200, {"env_id": "Pendulum-v1", "budget": 10, "gate_by_validation": True}, ["rollout/ep_rew_mean"])
    model.learn(1000, callback=CallbackList([run_log]), log_interval=None)  # type: ignore[arg-type]
    assert model.num_timesteps == 1000  # SB3's PPO: 1024, eight whole rollouts of 2 x 64
    assert model.rollout_buffer.buffer_size == (1000 - 7 * 128) // 2  # the last rollout: the 104 steps left
    steps = [int(r["time/total_timesteps"]) for r in rows(tmp_path)]
    assert steps == [200, 400, 600, 800, 1000], steps  # SB3 alone writes one row per update, or none
    last = rows(tmp_path)[-1]
    assert last["rollout/ep_rew_mean"] and last["train/value_loss"]  # episodes and the latest update's losses
    events = EventAccumulator(str(next(tmp_path.glob("events.out.tfevents.*"))))
    events.Reload()
    assert "_hparams_/session_start_info" in events.PluginTagToContent("hparams")
    assert "rollout/ep_rew_mean" in events.Tags()["scalars"]

    model.learn(200, callback=CallbackList([RunLog(200)]), reset_num_timesteps=False, log_interval=None)  # type: ignore[arg-type]
    assert model.num_timesteps == 1200  # a resumed run: whole rollouts again, then the rest
    model.learn(101, reset_num_timesteps=False, log_interval=None)  # type: ignore[arg-type]
    assert model.num_timesteps == 1302  # two environments step together: the next multiple of 2


def test_the_learner_trains_ppo_to_the_exact_length_and_sac_as_sb3_has_it() -> None:
    assert algorithm_class("ppo") is ExactLengthPPO
    assert algorithm_class("sac").__name__ == "SAC"
    with pytest.raises(ValueError, match="trains"):
        algorithm_class("dqn")


def test_the_log_interval_is_an_option_in_steps() -> None:
    assert config_from(["--log-interval", "500"]).log_interval == 500
    assert LearnerConfig().log_interval == 2048
    with pytest.raises(ValueError, match="log-interval"):
        config_from(["--log-interval", "0"])
    with pytest.raises(ValueError, match="at least 1"):
        RunLog(0)


def test_every_setting_becomes_a_tensorboard_hparam() -> None:
    config = config_from(["--types", "rating,comparison", "--type-costs", "rating=2", "--connect", "tcp/a:1"])
    values = hparams(config, {"n_steps": 128, "policy_kwargs": {"net_arch": [64]}})
    assert values["feedback_types"] == "rating,comparison" and values["type_costs"] == "rating=2.0"
    assert values["connect"] == "tcp/a:1" and values["mode"] == "none" and values["reward"] == "learned"
    assert values["algorithm.n_steps"] == 128 and "algorithm.policy_kwargs" not in values
    assert values["query_deadline_s"] == 3600.0 and values["gate_by_validation"] is True
    assert all(isinstance(v, bool | int | float | str) for v in values.values())
    assert {"env_id", "total_timesteps", "log_interval", "budget"} <= set(values)


def test_every_type_choice_is_a_row_of_the_choices_csv(tmp_path: Path) -> None:
    path = tmp_path / "logs" / "choices.csv"
    log = ChoiceLog(path, ["rating", "comparison"])
    first = TypeChoiceMade(0, "rating", 8, "untrained first", {"rating": float("inf"), "comparison": float("inf")})
    second = TypeChoiceMade(
        2048, "comparison", 8, "highest score", {"rating": 0.4, "comparison": 0.9}, {"rating": 1.0, "comparison": 0.5},
        {"rating": 0.4, "comparison": 0.45},
    )  # fmt: skip
    log.append([first])
    log.append([second])  # a later batch (or a resumed run) appends, under the same header
    with path.open() as f:
        written = list(csv.DictReader(f))
    assert [(r["step"], r["chosen"], r["reason"]) for r in written] == [
        ("0", "rating", "untrained first"),
        ("2048", "comparison", "highest score"),
    ]
    assert written[0]["uncertainty_rating"] == "inf" and written[0]["weight_rating"] == ""
    assert float(written[1]["score_comparison"]) == 0.45 and float(written[1]["weight_comparison"]) == 0.5
    assert written[1]["progress_comparison"] == ""  # measured only under --type-progress
    third = TypeChoiceMade(4096, "rating", 8, "highest score", {"rating": 0.4}, {"rating": 0.1}, {"rating": 0.04},
                           {"rating": 0.1})  # fmt: skip
    log.append([third])
    with path.open() as f:
        assert float(list(csv.DictReader(f))[2]["progress_rating"]) == 0.1


def test_a_choices_csv_begun_before_the_progress_columns_keeps_its_columns(tmp_path: Path) -> None:
    """A run resumed from before ``progress_<type>`` existed appends rows that fit its header."""
    path = tmp_path / "choices.csv"
    old = ["step", "chosen", "items", "reason", "uncertainty_rating", "weight_rating", "score_rating"]
    path.write_text(",".join(old) + "\n0,rating,8,untrained first,inf,,\n")
    later = TypeChoiceMade(10, "rating", 8, "highest score", {"rating": 0.5}, {"rating": 0.2}, {"rating": 0.1},
                           {"rating": 0.2})  # fmt: skip
    ChoiceLog(path, ["rating"]).append([later])
    with path.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == old and rows[2] == ["10", "rating", "8", "highest score", "0.5", "0.2", "0.1"]


def test_the_summary_says_items_asked_against_training_items_per_type() -> None:
    summary = RunSummary(
        env_id="Hopper-v5", algorithm="ppo", reward="learned", timesteps=20_000, wall_s=100.0, steps_per_s=200.0,
        final_return=40.0, feedback={"rating": 48, "description": 159, "correction": 10},
        unlabelled={"rating": 2, "correction": 40}, asked_per_type={"rating": 50, "description": 50, "correction": 50},
        asked_items=150, unanswered_queries=1, agent_cpu_s=120.0, feedback_cpu_s=30.0, training_cpu_s=20.0,
        planning_cpu_s=5.0,
    )  # fmt: skip
    text = summary.describe()
    assert "CPU: agent 120 s, feedback process 30 s (reward training 20 s, query planning 5 s)" in text
    assert "20,000 steps" in text
    assert (
        "items asked -> training items: rating 50 -> 48 (2 unlabelled), description 50 -> 159, correction 50 -> 10"
        in text
    )
    assert "a description one per cluster its segment touches" in text and "1 queries unanswered" in text


def test_ppo_takes_the_expert_recipe_where_it_trains_ppo_and_sb3_defaults_elsewhere() -> None:
    from experts.recipes import load_recipes
    from learner_client.agent.run import algorithm_kwargs

    cheetah = load_recipes()["HalfCheetah-v5"]
    kwargs = algorithm_kwargs(LearnerConfig(env_id="HalfCheetah-v5"))
    assert kwargs["gamma"] == cheetah.gamma == 0.98 and kwargs["n_steps"] == cheetah.algorithm_kwargs["n_steps"]
    assert algorithm_kwargs(LearnerConfig(env_id="Hopper-v5")) == {}  # its recipe is SAC: SB3's PPO defaults
    assert algorithm_kwargs(LearnerConfig(env_id="HalfCheetah-v5", algorithm="sac")) == {}
