"""Fixtures of the benchmark tools' tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.learners import run_learner


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 1,024-step true-reward run on the test environment (its agent, normalisation and config);
    tests that add to it work on a copy."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    run_learner(run_dir, "--reward", "true", "--timesteps", "1024")
    return run_dir
