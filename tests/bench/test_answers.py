"""``bench.learning.answers``: the share of "equal" answers over a run, read from the learner's own
query log (its real layout, made by ``FeedbackStore``)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from bench.learning.answers import main, pairwise_answers, phases, report
from learner_client.feedback.records import FeedbackStore


def _store_with_comparisons(run_dir: Path, preferences: list[str]) -> Path:
    path = run_dir / "feedback.sqlite"
    FeedbackStore(path)  # the tables, as a run makes them
    db = sqlite3.connect(path)
    for i, preference in enumerate(preferences):
        query_id = f"q{i}"
        db.execute("INSERT INTO queries (query_id, feedback_type, items, origin, status, created_at, query) "
                   "VALUES (?, 'comparison', 1, 'own', 'answered', ?, x'00')", (query_id, float(i)))  # fmt: skip
        db.execute("INSERT INTO labels (query_id, item, feedback_type, skipped, preference) "
                   "VALUES (?, 0, 'comparison', 0, ?)", (query_id, preference))  # fmt: skip
        for side, value in ((0, 10.0 + i), (1, 10.0)):
            db.execute("INSERT INTO recordings (query_id, item, side, episode_step, true_return, true_rewards) "
                       "VALUES (?, 0, ?, 0, ?, '[]')", (query_id, side, value))  # fmt: skip
    db.commit()
    db.close()
    return path


def test_equal_shares_per_phase_in_order_of_asking(tmp_path: Path) -> None:
    store = _store_with_comparisons(tmp_path, ["equal", "equal", "equal", "first", "equal", "first"])
    answers = pairwise_answers(store, "comparison")
    assert [p for p, _ in answers] == ["equal", "equal", "equal", "first", "equal", "first"]
    assert [g for _, g in answers] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]  # |side 0 - side 1|
    early, late = phases(answers, 2)
    assert (early["first"], early["last"], early["equal"], early["median_gap"]) == (1, 3, 1.0, 1.0)
    assert (late["first"], late["last"], late["equal"]) == (4, 6, 1 / 3)
    assert "comparison: 6 answered, 67% equal" in report(tmp_path, 2)


def test_a_run_without_a_query_log_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path)]) == 2
    assert "no feedback.sqlite" in capsys.readouterr().err
