"""A per-environment cache of the oracle's calibration set, shared by the benchmarks' fresh oracles.

Calibration (rollouts of every expert checkpoint, then segments cut from them) takes minutes; the
set depends only on the environment, the experts and the calibration settings, and the oracle checks
its fingerprint when it loads one (a stale copy is rebuilt, then copied back).
"""

from __future__ import annotations

import shutil
from pathlib import Path

CALIBRATION_FILE = "calibration.npz"


def _paths(cache_dir: Path, state_dir: Path, env_id: str) -> tuple[Path, Path]:
    return cache_dir / env_id / CALIBRATION_FILE, state_dir / env_id / CALIBRATION_FILE


def seed_calibration(cache_dir: Path, state_dir: Path, env_id: str) -> None:
    """Copy the cached calibration set into an oracle's state directory, unless it has its own."""
    cached, own = _paths(cache_dir, state_dir, env_id)
    if cached.is_file() and not own.is_file():
        own.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(cached, own)


def keep_calibration(cache_dir: Path, state_dir: Path, env_id: str) -> None:
    """Copy a ready oracle's calibration set back into the cache (it rebuilt a stale one)."""
    cached, own = _paths(cache_dir, state_dir, env_id)
    if own.is_file():
        cached.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(own, cached)
