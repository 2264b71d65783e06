"""``learner-demo``'s closing summary: the learned and true-reward runs beside the experts' and
random actions' returns (its formatting, and where those returns come from), without running it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from learner_client.agent.run import RunSummary
from learner_client.demo import ReferenceReturns, reference_returns, summary_text


def summary(reward: str, final_return: float | None, steps_per_s: float) -> RunSummary:
    return RunSummary(
        env_id="Walker2d-v5", algorithm="ppo", reward=reward, timesteps=60_000, wall_s=100.0, steps_per_s=steps_per_s,
        final_return=final_return, feedback={"rating": 40, "description": 130} if reward == "learned" else {},
        asked_per_type={"rating": 40, "description": 40} if reward == "learned" else {}, asked_items=80,
    )  # fmt: skip


def test_the_summary_shows_expert_and_random_returns_beside_both_runs() -> None:
    references = ReferenceReturns(3842.06, "3 experts' mean (evaluation.json)", -2.5, "30 episodes (evaluation.json)")
    text = summary_text("Walker2d-v5", summary("learned", 812.34, 300.0), summary("true", 1530.1, 400.0), references)
    lines = text.splitlines()
    assert "returns on Walker2d-v5 (true reward, undiscounted, per episode):" in lines
    row = {line.split("  ")[1].strip(): line for line in lines if line.startswith("  ") and "  (" in line}
    assert "812.3" in row["agent on the learned reward"] and "1,530.1" in row["agent on the true reward"]
    assert "3,842.1" in row["expert"] and "3 experts' mean" in row["expert"]
    assert "-2.5" in row["random actions"] and "30 episodes" in row["random actions"]
    assert "learned-reward return / true-reward return: 0.53; steps/s ratio: 0.75" in text
    assert "taught less than half" not in text
    assert "rating 40 -> 40, description 40 -> 130" in text  # items asked against training items


def test_unknown_returns_read_n_a_and_a_poor_run_is_flagged() -> None:
    references = ReferenceReturns(None, "no expert", 1.0, "5 episodes, played now")
    text = summary_text("Walker2d-v5", summary("learned", 100.0, 300.0), summary("true", 1000.0, 300.0), references)
    expert = next(line for line in text.splitlines() if line.startswith("  expert"))
    assert "n/a" in expert and "no expert" in expert
    assert "taught less than half" in text


def test_reference_returns_come_from_the_experts_evaluation_record(tmp_path: Path) -> None:
    env_dir = tmp_path / "Walker2d-v5"
    env_dir.mkdir()
    record = {
        "episodes": 30, "kept": ["seed0", "seed2"],
        "experts": {"seed0": {"mean": 3000.0}, "seed1": {"mean": 10.0}, "seed2": {"mean": 4000.0}},
        "random": {"returns": [-1.0, -3.0], "mean": -2.0},
    }  # fmt: skip
    (env_dir / "evaluation.json").write_text(json.dumps(record))
    references = reference_returns("Walker2d-v5", tmp_path)
    assert references.expert == 3500.0  # the kept experts' mean, as the model card says
    assert "2 experts' mean, 30 deterministic episodes each" in references.expert_source
    assert references.random == -2.0 and references.random_source.startswith("2 episodes")


def test_without_a_record_random_actions_are_played(tmp_path: Path) -> None:
    references = reference_returns("Hopper-v5", tmp_path, episodes=2)  # no experts there, no record
    assert references.expert is None and references.expert_source == "no expert"
    assert references.random is not None and references.random_source == "2 episodes, played now"


def test_a_run_resumed_already_finished_says_so_instead_of_a_speed() -> None:
    references = ReferenceReturns(3842.06, "3 experts' mean", -2.5, "30 episodes")
    text = summary_text("Walker2d-v5", summary("learned", 812.34, 0.0), summary("true", 1530.1, 400.0), references)
    assert "60,000 steps (already trained: nothing left to time), final true return 812.3" in text
    assert "steps/s ratio: n/a (a run had already finished here: remove its directory to time it again)" in text
    assert "nan" not in text


def test_a_run_directory_of_other_settings_is_refused_before_the_oracle_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from learner_client.agent.resume import write_config
    from learner_client.config import LearnerConfig
    from learner_client.demo import main

    earlier = LearnerConfig(env_id="Walker2d-v5", run_dir=tmp_path / "learned", reward_clip=True)  # before H9g
    earlier.run_dir.mkdir(parents=True)
    write_config(earlier)
    (earlier.run_dir / "feedback.sqlite").touch()
    assert main(["--run-dir", str(tmp_path)]) == 2
    captured = capsys.readouterr()
    assert "--reward-clip: the run's True, now False" in captured.err
    assert f"remove {tmp_path}, or pass another --run-dir" in captured.err
    assert "starting the oracle" not in captured.out
