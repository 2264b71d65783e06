"""``learner-client`` as a separate process with small settings, for the integration tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.support import TEST_ENV

SMALL_LEARNER = (
    "--n-envs", "2",
    "--segment-length", "20",
    "--items-per-query", "4",
    "--type-choice", "round_robin",
    "--reward-hidden", "32,32",
    "--reward-round-seconds", "2",
    "--checkpoint-every", "2000",
    "--no-progress",
)  # fmt: skip


def run_learner(run_dir: Path, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    command = [
        sys.executable,
        "-m",
        "learner_client.cli",
        "--env",
        TEST_ENV,
        "--run-dir",
        str(run_dir),
        *SMALL_LEARNER,
        *args,
    ]
    result = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=run_dir.parent,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert result.returncode == 0, f"learner-client exited with {result.returncode}:\n{result.stdout}\n{result.stderr}"
    return result
