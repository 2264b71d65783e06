"""Four machines made of network namespaces (issue 15): a router on a hub, two oracles for one
environment on two machines, four learners on a fourth. One oracle's machine is cut off mid-run:
the learners go on with the other oracle, finish, and nothing is lost or answered twice."""

from __future__ import annotations

import json
import sqlite3
import sys
import time
from pathlib import Path

import pytest

from network import processes
from tests.support import TEST_ENV, netns
from tests.support.learners import learner_command
from tests.support.servers import SMALL_SERVER

pytestmark = pytest.mark.skipif(netns.unavailable() is not None, reason=f"no namespaces: {netns.unavailable()}")

ROUTER_PORT = 7447
LEARNERS = 4
BUDGET = 32
"""Items each learner asks (4 per query: 8 queries)."""


def oracle_argv(answerer: str, state_dir: Path, expert_dir: Path, router: str) -> list[str]:
    return [sys.executable, "-m", "oracle_server.cli", "--env", TEST_ENV, "--answerer-id", answerer,
            "--state-dir", str(state_dir), "--expert-dir", str(expert_dir), "--workers", "1", *SMALL_SERVER,
            "--mode", "client", "--connect", router]  # fmt: skip


def answered_by(run_dir: Path) -> list[tuple[str, str, float, float | None, str | None]]:
    """(query id, status, created at, answered at, answerer) of every query the run logged."""
    db = run_dir / "feedback.sqlite"
    if not db.exists():
        return []
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as connection:
        return list(connection.execute("SELECT query_id, status, created_at, answered_at, answerer FROM queries"))


def wait_answering(lab: netns.Lab, answerer: str, router: str, log: Path) -> None:
    """Until ``answerer`` answers a rating through the router, asked from the learners' machine."""
    ask = [sys.executable, "-m", "oracle_server.ask", "--env", TEST_ENV, "--mode", "client", "--connect", router,
           "--answerer", answerer, "--types", "rating", "--wait", "240", "--length", "10"]  # fmt: skip
    done = lab.run("learners", ask, timeout=300)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}\n{log.read_text()}"


def test_learners_ride_out_an_oracle_cut_off_with_its_machine(tiny_expert_dir: Path, tmp_path: Path) -> None:
    with netns.Lab(["o1", "o2", "learners"]) as lab:
        lab.spawn("hub", [sys.executable, "-m", "network.router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}"],
                  tmp_path / "router.log")  # fmt: skip
        deadline = time.monotonic() + 30
        while "routing on" not in (tmp_path / "router.log").read_text(errors="replace"):
            assert time.monotonic() < deadline, (tmp_path / "router.log").read_text()
            time.sleep(0.1)
        oracles = {}
        for name in ("o1", "o2"):
            router = f"tcp/{lab.hub_address(name)}:{ROUTER_PORT}"
            argv = oracle_argv(name, tmp_path / name / "state", tiny_expert_dir, router)
            oracles[name] = lab.spawn(name, argv, tmp_path / f"{name}.log")
        learners_router = f"tcp/{lab.hub_address('learners')}:{ROUTER_PORT}"
        for name in ("o1", "o2"):
            wait_answering(lab, name, learners_router, tmp_path / f"{name}.log")

        runs = [tmp_path / f"learner{i}" / "run" for i in range(LEARNERS)]
        learners = []
        for i, run_dir in enumerate(runs):
            argv = learner_command(run_dir, "--timesteps", "6000", "--budget", str(BUDGET), "--types",
                                   "rating,comparison", "--seed", str(i), "--mode", "client", "--connect",
                                   learners_router, "--query-timeout", "5")  # fmt: skip
            run_dir.parent.mkdir(parents=True)
            learners.append(lab.spawn("learners", argv, run_dir.parent / "learner.log"))

        # Cut o1 off once it has answered every learner at least once, mid-run.
        deadline = time.monotonic() + 300
        while not all(any(a == "o1" for *_, a in answered_by(run)) for run in runs):
            assert time.monotonic() < deadline, [answered_by(run) for run in runs]
            assert all(p.poll() is None for p in learners), "a learner ended before o1 answered it"
            time.sleep(0.5)
        cut_at = time.time()
        lab.kill("o1")

        for run_dir, learner in zip(runs, learners, strict=True):
            assert learner.wait(600) == 0, (run_dir.parent / "learner.log").read_text()[-3000:]
        assert processes.stop(oracles["o2"], 30) == 0, (tmp_path / "o2.log").read_text()[-3000:]

    for run_dir in runs:
        rows = answered_by(run_dir)
        summary = json.loads((run_dir / "summary.json").read_text())
        statuses = {status for _, status, *_ in rows}
        assert statuses <= {"answered", "pending"} and summary["failed_queries"] == 0, rows
        asked_before_cut = [row for row in rows if row[2] < cut_at - 5]
        assert all(status == "answered" for _, status, *_ in asked_before_cut), "a query asked before the cut was lost"
        by = {answerer for *_, answerer in rows if answerer}
        assert by == {"o1", "o2"}, rows
        after_cut = [answerer for *_, answered_at, answerer in rows if answered_at and answered_at > cut_at + 1]
        assert after_cut and set(after_cut) == {"o2"}, rows  # it went on, with the oracle left
        assert len({query_id for query_id, *_ in rows}) == len(rows)  # each query once
        assert sum(summary["feedback"].values()) >= BUDGET * 3 // 4, summary  # the budget, but the last asks
