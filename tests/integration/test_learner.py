"""The learner end to end: ``oracle-server`` in one process, ``learner-client`` in another.

Short runs on Hopper-v5 (tiny experts) with a small budget asked round robin, so every type is
asked; then a resume of the same run directory, an export, and a run with no oracle at all.
"""

from __future__ import annotations

import csv
import json
import sqlite3
from pathlib import Path

import pytest

import protocol as p
from network.zenoh_config import free_port
from tests.support.learners import run_learner
from tests.support.servers import ServerProcess

pytestmark = pytest.mark.slow

def queries(run_dir: Path) -> list[dict[str, object]]:
    with sqlite3.connect(run_dir / "feedback.sqlite") as db:
        db.row_factory = sqlite3.Row
        return [
            dict(row)
            for row in db.execute("SELECT query_id, feedback_type, status, attempts, answered_at FROM queries")
        ]


@pytest.fixture(scope="module")
def first_run(oracle: ServerProcess, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("learner") / "run"
    run_learner(run_dir, "--timesteps", "6000", "--budget", "96", "--connect", oracle.endpoint)
    return run_dir


def test_a_short_run_asks_every_type_and_learns(first_run: Path) -> None:
    summary = json.loads((first_run / "summary.json").read_text())
    rows = queries(first_run)
    answered = {r["feedback_type"] for r in rows if r["status"] == "answered"}
    assert answered == {t.value for t in p.FeedbackType}, rows
    assert summary["asked_items"] <= 96
    assert summary["failed_queries"] == 0
    assert summary["reward_versions"] >= 1, summary
    # every type that got labels has a model; corrections by tiny experts may all be "none found"
    labelled = {t for t, n in summary["feedback"].items() if n > 0}
    assert labelled >= {"rating", "comparison", "demonstration", "description", "descriptive_preference"}, summary
    assert summary["wait_s"] < 1.0, summary  # the agent never waits on the network
    assert summary["reward_correlation"], summary
    with (first_run / "logs" / "progress.csv").open() as f:
        header = next(csv.reader(f))
    assert {"reward/version", "feedback/asked_items", "rollout/ep_rew_mean", "learner/wait_s"} <= set(header)
    assert list((first_run / "logs").glob("events.out.tfevents.*")), "no TensorBoard log"
    assert (first_run / "agent.zip").is_file()
    assert (first_run / "reward_models.npz").is_file()  # a resumed run scores with them at once


def test_a_resumed_run_does_not_ask_again(first_run: Path, oracle: ServerProcess) -> None:
    before = {r["query_id"]: r for r in queries(first_run)}
    result = run_learner(first_run, "--timesteps", "10000", "--budget", "120", "--connect", oracle.endpoint)
    assert "resuming" in result.stdout
    after = {r["query_id"]: r for r in queries(first_run)}
    for query_id, row in before.items():
        if row["status"] == "answered":  # not sent again: its record is untouched
            assert after[query_id]["answered_at"] == row["answered_at"]
            assert after[query_id]["attempts"] == row["attempts"]
    summary = json.loads((first_run / "summary.json").read_text())
    assert summary["timesteps"] >= 10_000
    assert summary["asked_items"] <= 120
    assert sum(summary["feedback"].values()) >= 1


def test_no_oracle_does_not_stall_or_crash(tmp_path: Path) -> None:
    """Nothing answers: queries are retried with backoff and stay pending or fail; training ends."""
    run_dir = tmp_path / "run"
    result = run_learner(
        run_dir, "--timesteps", "3000", "--budget", "16", "--connect", f"tcp/127.0.0.1:{free_port()}",
        "--query-timeout", "2",
    )  # fmt: skip
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["timesteps"] >= 3000
    assert sum(summary["feedback"].values()) == 0
    assert summary["reward_versions"] == 0
    assert all(r["status"] in ("pending", "failed") for r in queries(run_dir)), result.stdout
