"""Shared fixtures: tiny experts trained once per test session."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering (labelling tests), set before mujoco is imported

from pathlib import Path

import pytest

from experts.training import train_expert
from tests.support import TEST_ENV


@pytest.fixture(scope="session")
def tiny_expert_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two tiny PPO experts (with checkpoints and observation normalisation) for ``TEST_ENV``.

    They are barely trained (a few seconds each): enough to be better than random behaviour from
    most states, which is all the oracle's tests need.
    """
    directory = tmp_path_factory.mktemp("experts")
    for seed in (0, 1):
        train_expert(TEST_ENV, directory, timesteps=4096, seed=seed, n_checkpoints=2)
    return directory
