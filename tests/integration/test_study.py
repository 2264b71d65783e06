"""A labelling study end to end: one learner, people answering ratings and comparisons through
``labelling-server`` (a scripted person on its page's API), the simulated oracle answering
corrections and descriptions. The learner is configured as for the oracle alone, but for where
its queries go and a longer timeout."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from tests.support import TEST_ENV
from tests.support.learners import run_learner
from tests.support.people import ScriptedPerson
from tests.support.servers import running_labelling_server, running_server

pytestmark = pytest.mark.slow


def test_people_and_the_oracle_answer_one_learner(
    tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    oracle_dir, people_dir = tmp_path_factory.mktemp("study-oracle"), tmp_path_factory.mktemp("study-people")
    run_dir = tmp_path_factory.mktemp("study") / "run"
    oracle_args = ("--workers", "1", "--types", "correction,description")
    with (
        running_server(oracle_dir, "study-oracle", expert_dir=tiny_expert_dir, args=oracle_args) as oracle,
        running_labelling_server(
            people_dir, "study-people", expert_dir=None, args=("--types", "rating,comparison")
        ) as people,
    ):
        person = ScriptedPerson(people.web_url, name="pat", load_clips=False)
        person.start()
        try:
            run_learner(
                run_dir,
                "--timesteps", "4000",
                "--budget", "32",
                "--types", "rating,comparison,correction,description",
                "--connect", oracle.endpoint,
                "--connect", people.endpoint,
                "--query-timeout", "120",
            )  # fmt: skip
        finally:
            person.stop.set()
            person.join(timeout=10)
        assert not person.errors, person.errors
    with sqlite3.connect(run_dir / "feedback.sqlite") as db:
        rows = db.execute("SELECT feedback_type, status, answerer, items FROM queries").fetchall()
    answered = [r for r in rows if r[1] == "answered"]
    by_type = {t: {r[2] for r in answered if r[0] == t} for t in ("rating", "comparison", "correction", "description")}
    assert by_type == {
        "rating": {"study-people"},
        "comparison": {"study-people"},
        "correction": {"study-oracle"},
        "description": {"study-oracle"},
    }, rows
    with sqlite3.connect(people_dir / "state" / TEST_ENV / "labels.sqlite") as db:
        labelled = db.execute("SELECT feedback_type, person, answer FROM answers").fetchall()
    people_items = sum(r[3] for r in answered if r[2] == "study-people")
    assert len(labelled) == people_items and {r[1] for r in labelled} == {"pat"}
    assert {r[2] for r in labelled if r[0] == "rating"} == {"7"}
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["timesteps"] >= 4000
