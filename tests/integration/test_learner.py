"""The learner end to end: ``oracle-server`` in one process, ``learner-client`` in another.

Short runs on Hopper-v5 (tiny experts) with a small budget asked round robin, so every type is
asked; then a resume of the same run directory, an export, and a run with no oracle at all. The
module's oracle also answers ``oracle-ask``.
"""

from __future__ import annotations

import csv
import json
import sqlite3
from pathlib import Path

import pytest

import protocol as p
from network.zenoh_config import free_port
from oracle_server import ask
from tests.support import TEST_ENV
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
    run_learner(
        run_dir, "--timesteps", "6000", "--budget", "96", "--connect", oracle.endpoint, "--log-interval", "1000"
    )
    return run_dir


def test_a_short_run_asks_every_type_and_learns(first_run: Path) -> None:
    summary = json.loads((first_run / "summary.json").read_text())
    assert summary["timesteps"] == 6000  # exactly (SB3's PPO: 8192, two whole rollouts of 2 x 2048)
    rows = queries(first_run)
    answered = {r["feedback_type"] for r in rows if r["status"] == "answered"}
    assert answered == {t.value for t in p.FeedbackType}, rows
    assert summary["asked_items"] <= 96
    assert summary["failed_queries"] == 0
    assert summary["reward_versions"] >= 1, summary
    # every type that got labels has a model; corrections by tiny experts may all be "none found"
    labelled = {t for t, n in summary["feedback"].items() if n > 0}
    assert labelled >= {"rating", "comparison", "demonstration", "description", "descriptive_preference"}, summary
    # the agent never waits on the network: its contacts with the feedback side (hand-overs, new models, the
    # model lock) take a second at most alone (0.15 s measured), up to 1.2 s with four busy processes on two cores
    assert summary["wait_s"] < max(1.0, 0.05 * summary["wall_s"]), summary
    assert summary["reward_correlation"], summary
    assert summary["asked_per_type"] and sum(summary["asked_per_type"].values()) == summary["asked_items"], summary
    # where the CPU went: the feedback process trained models and planned queries, within its own total
    assert summary["agent_cpu_s"] > 0 and summary["training_cpu_s"] > 0 and summary["planning_cpu_s"] > 0, summary
    assert summary["training_cpu_s"] + summary["planning_cpu_s"] <= summary["feedback_cpu_s"], summary
    with (first_run / "logs" / "progress.csv").open() as f:
        progress = list(csv.DictReader(f))
    header = set(progress[0])
    assert {"reward/version", "feedback/asked_items", "rollout/ep_rew_mean", "learner/wait_s"} <= header
    assert {"learner/agent_cpu_s", "learner/feedback_cpu_s", "learner/training_cpu_s"} <= header, header
    assert [int(r["time/total_timesteps"]) for r in progress] == list(range(1000, 6001, 1000))  # --log-interval
    assert {"rollout/learned_ep_rew_mean", "feedback/asked_rating", "chooser/chosen_rating"} <= header, header
    assert {f"reward/{loss}_{t}" for t in labelled for loss in ("train_loss", "validation_loss")} & header, header
    assert any(h.startswith("chooser/uncertainty_") for h in header), header
    clipped = [float(r["rollout/clipped_share"]) for r in progress if r.get("rollout/clipped_share")]
    assert clipped and all(0.0 <= share <= 1.0 for share in clipped), progress  # rows after the first model
    with (first_run / "logs" / "choices.csv").open() as f:
        choices = list(csv.DictReader(f))
    assert len(choices) == len(rows), (choices, rows)  # one per query sent
    assert {c["chosen"] for c in choices} == answered and all(c["reason"] == "in turn" for c in choices)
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
    assert summary["timesteps"] == 10_000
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
    assert summary["timesteps"] == 3000
    assert sum(summary["feedback"].values()) == 0
    assert summary["reward_versions"] == 0
    assert all(r["status"] in ("pending", "failed") for r in queries(run_dir)), result.stdout


def test_oracle_ask_says_the_scale_the_returns_and_what_each_answer_means(
    oracle: ServerProcess, capsys: pytest.CaptureFixture[str]
) -> None:
    code = ask.main(["--env", TEST_ENV, "--connect", oracle.endpoint, "--length", "20", "--timeout", "60"])
    out = capsys.readouterr().out
    assert code == 0, out
    header = [line for line in out.splitlines() if line.startswith(("  segment A:", "  rating scale:"))]
    assert len(header) == 2, out
    assert "true return" in header[0] and "(discounted, gamma" in header[0], out
    assert header[1].startswith("  rating scale: 1-10, equal bins of the discounted return"), out
    answers = {line.split()[0]: line for line in out.splitlines() if " ms  " in line}
    assert set(answers) == {t.value for t in p.FeedbackType}, out
    assert "of 10: return" in answers["rating"] or "skipped" in answers["rating"], out
    assert any(w in answers["comparison"] for w in ("the first is better", "the second is better", "equal")), out
    assert "a demonstration of" in answers["demonstration"] and "own:" in answers["demonstration"], out
    assert any(w in answers["correction"] for w in ("beats the segment's", "none better found", "not above")), out
    assert "clusters; their judged reward" in answers["description"], out
    assert (
        "judged region rewards" in answers["descriptive_preference"] or "skipped" in answers["descriptive_preference"]
    )
