"""Progress lines of the long start-up steps: a line at the start, one every few seconds with the
count done so far, one at the end; the calibration logs them as it collects its steps."""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import pytest

import ground_truth.progress
from experts.loading import ExpertFiles
from ground_truth.config import WorldConfig
from ground_truth.pool import GroundTruthPool
from ground_truth.progress import ProgressReport
from ground_truth.world import load_or_build_calibration
from tests.support import TEST_ENV


def test_a_step_says_how_far_it_has_come_while_it_runs() -> None:
    lines: list[str] = []
    done = [0]
    with ProgressReport(lines.append, "calibrating the rating bins", total=40, unit="segments", done=lambda: done[0],
                        every_s=0.02):  # fmt: skip
        for _ in range(4):
            time.sleep(0.06)
            done[0] += 10
    assert lines[0] == "calibrating the rating bins: 0/40 segments (0 %), 0 s"
    assert re.fullmatch(r"calibrating the rating bins: done in \d+ s", lines[-1])
    middle = lines[1:-1]
    assert len(middle) >= 3, lines  # one every 0.02 s over ~0.24 s
    counts = [int(re.search(r": (\d+)/40 segments \((\d+) %\)", line).group(1)) for line in middle]  # type: ignore[union-attr]
    assert counts == sorted(counts) and 0 < counts[-1] <= 40, lines


def test_a_step_without_a_count_says_its_time_and_a_failure_says_so() -> None:
    lines: list[str] = []
    with pytest.raises(RuntimeError), ProgressReport(lines.append, "clusters: fitting", every_s=0.01):
        time.sleep(0.05)
        raise RuntimeError("no")
    assert lines[0] == "clusters: fitting ..."
    assert all(re.fullmatch(r"clusters: fitting: \d+ s", line) for line in lines[1:-1]) and len(lines) > 2
    assert re.fullmatch(r"clusters: fitting: failed after \d+ s \(RuntimeError\)", lines[-1])


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="positive"):
        ProgressReport(print, "x", every_s=0)
    with pytest.raises(ValueError, match="done"):
        ProgressReport(print, "x", total=3)


def test_calibration_logs_its_progress(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Collected in the serving process (``--workers 0``): the count is the same shared one workers add to."""
    monkeypatch.setattr(ground_truth.progress, "PROGRESS_EVERY_S", 0.005)
    config = WorldConfig(env_id=TEST_ENV, expert_dir=None, state_dir=tmp_path, n_workers=0, calibration_steps=3000,
                         calibration_segments=5)  # fmt: skip
    pool = GroundTruthPool(TEST_ENV, (), (), n_workers=0, rtol=1e-5, atol=1e-5)
    log = logging.getLogger("test.calibration")
    with caplog.at_level(logging.INFO, logger="test.calibration"):
        calibration, fresh = load_or_build_calibration(config, pool, ExpertFiles((), ()), log.info)
    pool.close()
    assert fresh and len(calibration) == 5
    lines = [r.getMessage() for r in caplog.records if r.name == "test.calibration"]
    progress = [line for line in lines if line.startswith("calibrating the rating bins")]
    assert progress[0] == "calibrating the rating bins: 0/3,000 steps (0 %), 0 s", lines
    assert re.fullmatch(r"calibrating the rating bins: done in \d+ s", progress[-1]), lines
    counted = [re.search(r"(\d[\d,]*)/3,000 steps", line) for line in progress[1:-1]]
    assert counted and all(c is not None for c in counted), lines  # lines while it collected
    assert any(line.startswith("calibration: collecting 3,000 steps from each of 1 policies") for line in lines)
    assert pool.collected_steps() == 3000
