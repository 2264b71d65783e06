"""The learner's command line is generated from ``LearnerConfig``: defaults once, help for every
option, ``--config FILE`` under the options, and the effective config.toml reads back the same."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from common import settings
from learner_client.cli import config_from, parser
from learner_client.config import LearnerConfig, RewardSource, TypeChoice, TypePhase, parse_type_phases
from protocol import FeedbackType


def test_no_options_give_the_dataclass_defaults() -> None:
    assert config_from([]) == LearnerConfig()


def test_every_option_has_help_with_its_default() -> None:
    actions = [a for a in parser()._actions if a.option_strings and a.dest != "help"]
    assert len(actions) == len(dataclasses.fields(LearnerConfig)) + 1  # every field, and --config
    for action in actions:
        assert action.help and len(action.help) > 12, action.option_strings
    text = parser().format_help()
    assert "--timesteps" in text and "(default: 100000)" in text and "(default: 128,128,128)" in text


def test_options_parse_into_typed_fields() -> None:
    config = config_from(["--env", "HalfCheetah-v5", "--timesteps", "300000", "--types", "comparison,rating",
                          "--type-mix", "rating=2", "--connect", "tcp/a:1", "--connect", "tcp/b:2", "--no-gating",
                          "--reward", "true", "--type-choice", "mix", "--reward-hidden", "64,64"])  # fmt: skip
    assert config.env_id == "HalfCheetah-v5" and config.total_timesteps == 300_000
    assert config.feedback_types == (FeedbackType.COMPARISON, FeedbackType.RATING)
    assert config.type_mix == {FeedbackType.RATING: 2.0} and config.connect == ("tcp/a:1", "tcp/b:2")
    assert config.gate_by_validation is False and config.reward is RewardSource.TRUE
    assert config.type_choice is TypeChoice.MIX and config.reward_hidden == (64, 64)


def test_bad_values_exit_2_naming_the_option(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--types", "ranking"], ["--timesteps", "many"], ["--type-choice", "best"]):
        with pytest.raises(SystemExit) as stopped:
            config_from(argv)
        assert stopped.value.code == 2
        assert argv[0] in capsys.readouterr().err


def test_a_config_file_sits_under_the_options(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('env_id = "Hopper-v5"\nbudget = 300\nfeedback_types = ["rating", "description"]\n'
                    'type_costs = {demonstration = 3}\nconnect = ["tcp/127.0.0.1:7447"]\n')  # fmt: skip
    config = config_from(["--config", str(path), "--budget", "500"])
    assert config.env_id == "Hopper-v5" and config.budget == 500
    assert config.feedback_types == (FeedbackType.RATING, FeedbackType.DESCRIPTION)
    assert config.type_costs == {FeedbackType.DEMONSTRATION: 3.0} and config.connect == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("budgett = 3\n", "unknown setting budgett"), ('budget = "lots"\n', "budget"), ("budget = \n", "run.toml")],
)
def test_a_bad_config_file_exits_2_naming_the_file_and_key(
    tmp_path: Path, text: str, fragment: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(SystemExit) as stopped:
        config_from(["--config", str(path)])
    assert stopped.value.code == 2 and fragment in capsys.readouterr().err


def test_the_effective_config_reads_back_to_the_same_config(tmp_path: Path) -> None:
    config = config_from(["--env", "Swimmer-v5", "--types", "comparison,rating", "--type-mix", "comparison=1.5",
                          "--listen", "tcp/127.0.0.1:9", "--reward-shift", "0", "--no-progress",
                          "--type-phases", "0.25:rating;0.5:comparison,rating", "--gate-types", "rating"])  # fmt: skip
    path = tmp_path / "config.toml"
    path.write_text(settings.to_toml(config))
    assert config_from(["--config", str(path)]) == config


def test_the_oracles_effective_config_reads_back_to_the_same_config(tmp_path: Path) -> None:
    from oracle_server.cli import configs_from_args
    from oracle_server.config import DescriptivePreferenceVariant

    config, _, _ = configs_from_args(["--env", "Hopper-v5", "--no-experts", "--beta", "0.5", "--rationality", "2",
                                      "--types", "rating,comparison", "--clusters", "50",
                                      "--descriptive-preference", "sampled-clusters"])  # fmt: skip
    assert config.world.expert_dir is None and config.teacher.rationality == 2.0 and config.world.n_clusters == 50
    assert config.descriptive_preference is DescriptivePreferenceVariant.SAMPLED_CLUSTERS
    path = tmp_path / "oracle.toml"
    path.write_text(settings.to_toml(config))
    again, _, _ = configs_from_args(["--config", str(path)])
    assert again == config
    over, _, _ = configs_from_args(["--config", str(path), "--beta", "0", "--expert-dir", str(tmp_path)])
    assert over.teacher.beta == 0.0 and over.world.expert_dir == tmp_path and over.world.n_clusters == 50


def test_the_labelling_server_has_its_own_world_defaults() -> None:
    from labelling_server.cli import configs_from_args

    config, service, _ = configs_from_args(["--env", "Hopper-v5", "--max-pending", "7"])
    assert (config.world.n_clusters, config.world.n_workers, str(config.world.state_dir)) == (50, 1, "labelling_state")
    assert service.n_threads == 7 and service.answerer_id.startswith("labelling-")


def test_type_phases_parse_in_order_and_bad_ones_say_what_is_expected() -> None:
    assert parse_type_phases("0.2:description; 0.7:description,comparison") == (
        TypePhase(0.2, (FeedbackType.DESCRIPTION,)),
        TypePhase(0.7, (FeedbackType.DESCRIPTION, FeedbackType.COMPARISON)),
    )
    for text in ("description", "0:rating", "1:rating", "0.5:rating;0.4:comparison", "x:rating", "0.5:ranking"):
        with pytest.raises(ValueError, match=r"expected phases|known"):
            parse_type_phases(text)


def test_a_phase_naming_a_type_the_run_does_not_ask_for_is_refused() -> None:
    from learner_client.feedback.process import validate

    config = config_from(["--types", "comparison", "--type-phases", "0.5:description", "--connect", "tcp/a:1"])
    with pytest.raises(ValueError, match="--type-phases names types this run does not ask for: \\['description'\\]"):
        validate(config)
    validate(dataclasses.replace(config, feedback_types=(FeedbackType.COMPARISON, FeedbackType.DESCRIPTION)))


def test_a_switch_has_a_flag_for_each_state_and_the_last_one_wins() -> None:
    assert config_from(["--no-reward-clip"]).reward_clip is False
    assert config_from(["--reward-clip"]).reward_clip is True
    assert config_from(["--no-reward-clip", "--reward-clip"]).reward_clip is True
    assert config_from(["--gate-by-validation", "--no-gating"]).gate_by_validation is False
    assert config_from([]).type_progress is True and config_from(["--no-type-progress"]).type_progress is False
    clip = next(a for a in parser()._actions if "--reward-clip" in a.option_strings)
    assert clip.option_strings == ["--reward-clip", "--no-reward-clip"] and clip.help
    assert "--reward-clip turns on, --no-reward-clip off" in clip.help


def test_command_line_gives_the_options_that_set_a_value_and_they_parse_back() -> None:
    assert settings.command_line(LearnerConfig, "type_progress", False) == ["--no-type-progress"]
    assert settings.command_line(LearnerConfig, "reward_clip", True) == ["--reward-clip"]
    assert settings.command_line(LearnerConfig, "type_yield", True) == ["--type-yield"]
    assert settings.command_line(LearnerConfig, "seed", 3) == ["--seed", "3"]
    every_type = [t.value for t in FeedbackType]
    args = settings.command_line(LearnerConfig, "gate_types", every_type)
    assert config_from(args).gate_types == tuple(FeedbackType)
    assert not config_from(settings.command_line(LearnerConfig, "type_progress", False)).type_progress
