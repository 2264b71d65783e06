"""``bench.learning.choices``: where a run's budget went per phase, read from the ``choices.csv`` the
learner writes (made here by its own ``ChoiceLog``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.learning.choices import main, phases, read_choices, report
from learner_client.agent.callback import ChoiceLog
from learner_client.messages import TypeChoiceMade


def _run_with_choices(run_dir: Path) -> Path:
    log = ChoiceLog(run_dir / "logs" / "choices.csv", ["rating", "correction"])
    inf = float("inf")
    log.append([
        TypeChoiceMade(0, "rating", 8, "untrained first", {"rating": inf, "correction": inf}),
        TypeChoiceMade(0, "correction", 8, "untrained first", {"rating": 0.5, "correction": inf}),
        TypeChoiceMade(400, "correction", 8, "highest score", {"rating": 0.5, "correction": 0.7},
                       {"rating": 0.2, "correction": 0.8}, {"rating": 0.1, "correction": 0.56}),
        TypeChoiceMade(999, "rating", 4, "highest score", {"rating": 0.3, "correction": 0.7},
                       {"rating": 0.5, "correction": 0.08}, {"rating": 0.15, "correction": 0.056},
                       {"rating": 1.0, "correction": 0.1}),
    ])  # fmt: skip
    return run_dir


def test_items_and_measures_per_phase_of_the_steps(tmp_path: Path) -> None:
    types, rows = read_choices(_run_with_choices(tmp_path) / "logs" / "choices.csv")
    assert types == ["rating", "correction"] and len(rows) == 4
    early, late = phases(types, rows, 2)
    assert (early.first, early.last, late.first, late.last) == (0, 499, 500, 999)
    assert early.items == {"rating": 8, "correction": 16} and late.items == {"rating": 4, "correction": 0}
    assert early.mean("uncertainty", "rating") == pytest.approx(0.5)  # inf (no model yet) is not averaged
    assert early.mean("uncertainty", "correction") == pytest.approx(0.7)
    assert early.mean("progress", "correction") is None and late.mean("progress", "correction") == 0.1
    text = report(tmp_path, 2)
    assert "4 queries, 28 items: rating 12, correction 16" in text
    assert "| 0-499 | 8 (0.50 / 0.20 / -) | 16 (0.70 / 0.80 / -) |" in text
    assert "| 500-999 | 4 (0.30 / 0.50 / 1.00) | 0 (0.70 / 0.08 / 0.10) |" in text


def test_a_run_without_choices_or_a_file_that_is_not_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path)]) == 2
    assert "a true-reward run asks nothing" in capsys.readouterr().err
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "choices.csv").write_text("a,b\n1,2\n")
    assert main([str(tmp_path)]) == 2
    assert "not a choices log" in capsys.readouterr().err
    _run_with_choices(tmp_path / "run")
    assert main([str(tmp_path / "run"), "--bins", "1"]) == 0
    assert "| 0-999 | 12" in capsys.readouterr().out
