"""A resume keeps the run's own settings: one that would change what the run learns is refused
(with a typed error, before anything is written), unless the command accepts it; then the changes
are recorded. Changing the length, the budget or the answerers' address is a plain resume."""

from __future__ import annotations

import json
import subprocess
from dataclasses import replace
from pathlib import Path

import pytest

from learner_client.agent.resume import (
    RESUMES_FILE,
    ChangedSettingsError,
    changed_settings,
    check_resume,
    record_resume,
    write_config,
)
from learner_client.config import LearnerConfig, RewardSource
from protocol import FeedbackType
from tests.support.learners import learner_command, run_learner


def started_run(tmp_path: Path, **settings: object) -> LearnerConfig:
    """A run directory as a run leaves it once it has asked something: its settings and its feedback log."""
    config = LearnerConfig(run_dir=tmp_path / "run", **settings)  # type: ignore[arg-type]
    config.run_dir.mkdir()
    write_config(config)
    (config.run_dir / "feedback.sqlite").touch()
    return config


def test_a_changed_default_is_refused_with_the_run_s_value_and_the_ways_on(tmp_path: Path) -> None:
    run = started_run(tmp_path, reward_clip=True, gate_types=tuple(FeedbackType))  # as a run before H9g
    with pytest.raises(ChangedSettingsError) as refused:
        check_resume(replace(run, reward_clip=False, gate_types=(FeedbackType.RATING,)))
    assert [c.name for c in refused.value.changes] == ["gate_types", "reward_clip"]
    message = str(refused.value)
    assert "--reward-clip: the run's True, now False" in message
    assert "--gate-types: the run's rating,comparison,demonstration,correction,description,descriptive_preference" \
           ", now rating" in message  # fmt: skip
    assert f"--config {run.run_dir / 'config.toml'}" in message and "--accept-changed-settings" in message


def test_length_budget_and_address_may_change_and_are_listed(tmp_path: Path) -> None:
    run = started_run(tmp_path, connect=("tcp/127.0.0.1:7447",))
    later = replace(run, total_timesteps=500_000, budget=3000, connect=("tcp/127.0.0.1:9000",), progress_bar=False)
    changes = check_resume(later)
    assert {c.name for c in changes} == {"total_timesteps", "budget", "connect", "progress_bar"}
    assert check_resume(run) == []
    (change,) = check_resume(replace(run, total_timesteps=7))
    assert change.describe() == "--timesteps: the run's 100000, now 7"  # the option's own flag


def test_accepted_changes_are_returned_and_recorded(tmp_path: Path) -> None:
    run = started_run(tmp_path, seed=0)
    changes = check_resume(replace(run, seed=1, accept_changed_settings=True))
    record_resume(run.run_dir, 4096, changes)
    (line,) = (run.run_dir / RESUMES_FILE).read_text().splitlines()
    record = json.loads(line)
    assert record["at_timesteps"] == 4096
    assert record["changes"]["seed"] == {"run": 0, "now": 1, "recorded": True}
    assert record["changes"]["accept_changed_settings"]["now"] is True


def test_a_new_directory_or_one_without_state_is_no_resume(tmp_path: Path) -> None:
    config = LearnerConfig(run_dir=tmp_path / "run")
    assert changed_settings(config) == ([], [])
    config.run_dir.mkdir()
    write_config(replace(config, seed=5))  # a run that stopped before it asked or trained anything
    assert check_resume(config) == []


def _predating(run: LearnerConfig, *names: str) -> None:
    saved = json.loads((run.run_dir / "config.json").read_text())
    for name in names:
        del saved[name]
    (run.run_dir / "config.json").write_text(json.dumps(saved))


def test_a_setting_the_run_predates_is_listed_not_refused(tmp_path: Path) -> None:
    run = started_run(tmp_path)
    _predating(run, "type_yield")  # came off, as runs before it were
    (change,) = check_resume(run)
    assert change.name == "type_yield" and not change.recorded
    assert change.describe() == "--type-yield: not recorded (the run predates it), now False"


def test_a_predated_setting_whose_default_changed_since_is_what_the_run_did_then(tmp_path: Path) -> None:
    """A run from before --type-progress chose types without progress; today's default weighs by it: resumed
    with today's default it would switch silently."""
    run = started_run(tmp_path)
    _predating(run, "type_progress", "reward_clip")
    ran_then = r"--type-progress: not recorded \(the run predates it; it ran as False\), now True"
    with pytest.raises(ChangedSettingsError, match=ran_then) as refused:
        check_resume(run)
    # its config.toml predates the settings too: the way on with its own names what it did then
    assert f"--config {run.run_dir / 'config.toml'} --no-type-progress --reward-clip (options" in str(refused.value)
    assert check_resume(replace(run, type_progress=False, reward_clip=True)) == []  # as it ran: a plain resume
    defining, _ = changed_settings(replace(run, type_progress=False))  # today's unclipped default, where it clipped
    assert [(c.name, c.run, c.now, c.recorded) for c in defining] == [("reward_clip", True, False, False)]


def test_a_setting_that_only_qualifies_another_is_free_while_that_one_is_off(tmp_path: Path) -> None:
    """Learnt-shift runs before H9l paid the level from the first fit: resumed with today's default they would
    wait for a fall, so they are asked; a fixed-shift run of that time is not, as the setting changes nothing there."""
    (tmp_path / "fixed").mkdir(), (tmp_path / "learnt").mkdir()
    fixed = started_run(tmp_path / "fixed")
    _predating(fixed, "shift_after_termination")
    (change,) = check_resume(fixed)
    assert (change.name, change.run, change.now, change.recorded) == ("shift_after_termination", False, True, False)
    learnt = started_run(tmp_path / "learnt", learn_shift=True)
    _predating(learnt, "shift_after_termination")
    with pytest.raises(ChangedSettingsError, match="--shift-after-termination"):
        check_resume(learnt)
    assert check_resume(replace(learnt, shift_after_termination=False)) == []
    with pytest.raises(ChangedSettingsError, match="--learn-shift"):  # turning the qualified one on is still asked
        check_resume(replace(fixed, learn_shift=True))


def test_a_true_reward_run_is_defined_by_its_agent_alone(tmp_path: Path) -> None:
    run = started_run(tmp_path, reward=RewardSource.TRUE, reward_clip=True)
    assert [c.name for c in check_resume(replace(run, reward_clip=False, budget=5))] == ["budget", "reward_clip"]
    with pytest.raises(ChangedSettingsError):
        check_resume(replace(run, n_envs=8))
    with pytest.raises(ChangedSettingsError):
        check_resume(replace(run, reward=RewardSource.LEARNED))


def test_the_command_refuses_in_one_line_and_leaves_the_run_as_it_was(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    run_learner(run_dir, "--reward", "true", "--timesteps", "512", "--seed", "3")
    saved = (run_dir / "config.json").read_text()
    refused = subprocess.run(learner_command(run_dir, "--reward", "true", "--timesteps", "1024", "--seed", "4"),
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert refused.returncode == 2, refused.stderr
    assert refused.stderr.startswith("learner-client: ") and "--seed: the run's 3, now 4" in refused.stderr
    assert "Traceback" not in refused.stderr
    assert (run_dir / "config.json").read_text() == saved
    accepted = ("--reward", "true", "--timesteps", "1024", "--seed", "4", "--accept-changed-settings")
    resumed = run_learner(run_dir, *accepted)
    assert "resuming" in resumed.stdout
    (line,) = (run_dir / RESUMES_FILE).read_text().splitlines()
    assert json.loads(line)["changes"]["seed"] == {"run": 3, "now": 4, "recorded": True}
    assert json.loads((run_dir / "summary.json").read_text())["timesteps"] == 1024
