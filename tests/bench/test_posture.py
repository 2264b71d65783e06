"""The posture replay refuses what is not a learner run, and environments it has no indices for."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.learning.posture import main, replay


def test_a_directory_without_an_agent_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--run-dir", str(tmp_path)]) == 2
    assert "holds no agent.zip" in capsys.readouterr().err


def test_an_environment_without_posture_indices_is_named(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"env_id": "Swimmer-v5", "algorithm": "ppo"}))
    with pytest.raises(ValueError, match="no posture indices for Swimmer-v5"):
        replay(tmp_path, episodes=1, deterministic=True)
