"""``learner-client evaluate``: what it refuses (a run it plays is in tests/bench/test_learning_grid.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from learner_client.agent.evaluation import evaluate_run
from learner_client.cli import main


def test_a_directory_without_a_run_is_refused_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", "--run-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "agent.zip does not exist" in err and err.count("\n") == 1


def test_at_least_one_episode(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="at least one episode"):
        evaluate_run(tmp_path, episodes=0)
