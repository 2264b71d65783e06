"""The export end to end: ``oracle-server`` with the shipped experts and a short ``learner-client``
run, each in its own process, then ``learner-client export`` of the run directory, read back: every
answered item, the agent's segments with the true rewards and next observations its process
recorded, the oracle's status as the learner read it, imitation's trajectories of the demonstrations."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from experts import SHIPPED_EXPERT_DIR
from learner_client.dataset.imitation import trajectory_fields_of
from tests.support.learners import run_learner
from tests.support.servers import running_server
from tests.support.tables import read_parquet

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("export")
    run_dir, out = root / "run", root / "export"
    with running_server(root / "oracle", "export-oracle", expert_dir=SHIPPED_EXPERT_DIR) as oracle:
        run_learner(run_dir, "--timesteps", "4000", "--budget", "48", "--connect", oracle.endpoint)
    command = [sys.executable, "-m", "learner_client.cli", "export", "--run-dir", str(run_dir), "--out", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return run_dir, out


def test_a_real_run_exports_every_answered_item(exported: tuple[Path, Path]) -> None:
    run_dir, out = exported
    with sqlite3.connect(run_dir / "feedback.sqlite") as db:
        labels = dict(db.execute("SELECT feedback_type, COUNT(*) FROM labels GROUP BY feedback_type").fetchall())
        answered = {row[0] for row in db.execute("SELECT query_id FROM queries WHERE status = 'answered'")}
    assert len(labels) == 6, labels  # round robin: every type asked and answered
    for feedback_type, count in labels.items():
        assert len(read_parquet(out / f"{feedback_type}.parquet")) == count
    queries = read_parquet(out / "queries.parquet")
    assert set(queries.loc[queries["status"] == "answered", "query_id"]) == answered
    assert queries.loc[queries["status"] == "answered", "latency_s"].gt(0).all()


def test_the_agents_recordings_and_the_oracles_status_reach_the_export(exported: tuple[Path, Path]) -> None:
    _, out = exported
    segments = read_parquet(out / "segments.parquet")
    agent = segments[segments["source"] == "agent"]
    assert len(agent) > 0 and (agent["true_source"] == "recorded").all()  # through the agent's pipe and the planner
    assert agent["next_observation"].notna().all() and agent["episode_step"].notna().all()
    shown = segments[segments["source"] == "answerer"]
    assert set(shown["role"]) == {"demonstration", "correction"} and shown["true_source"].notna().all()
    answerers = read_parquet(out / "answerers.parquet")
    assert (answerers["answerer"] == "export-oracle").all() and {"beta", "gamma", "rating_edges"} <= set(answerers)
    facts = read_parquet(out / "run.parquet").iloc[0]
    assert (facts["env_id"], facts["gamma_source"]) == ("Hopper-v5", "answerer_status")


def test_the_demonstrations_become_imitation_trajectories(exported: tuple[Path, Path]) -> None:
    _, out = exported
    rows = [r for r in pq.read_table(out / "segments.parquet").to_pylist() if r["role"] == "demonstration"]
    replayed = [r for r in rows if r["true_source"] == "replayed"]  # the default oracle adds no noise
    assert replayed and len(replayed) == len(rows)
    for row in replayed:
        fields = trajectory_fields_of(row)
        assert len(fields["obs"]) == len(fields["acts"]) + 1 == row["length"] + 1
        assert fields["rews"].shape == (row["length"],)
