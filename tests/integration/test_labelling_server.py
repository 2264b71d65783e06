"""``labelling-server`` as a process: people's access, one person per query, leases, checked answers,
the answer log, a subset of types, and a clean stop with queries still waiting."""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

import protocol as p
from network.asker import FeedbackClient
from protocol import ErrorCode, FeedbackType
from tests.support import TEST_ENV
from tests.support.people import PageClient
from tests.support.servers import (
    ServerProcess,
    open_session,
    running_labelling_server,
    start_labelling_server,
    stop_server,
    wait_ready,
)

pytestmark = pytest.mark.slow

TOKEN = "s3cret"
LEASE_S = 2.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """People answer ratings and comparisons only; an access token; short leases."""
    workdir = tmp_path_factory.mktemp("labelling")
    args = ("--types", "rating,comparison", "--token", TOKEN, "--lease-timeout", str(LEASE_S))
    with running_labelling_server(workdir, "lab-people", expert_dir=None, args=args) as running:
        yield running


@pytest.fixture(scope="module")
def client(server: ServerProcess) -> Iterator[FeedbackClient]:
    with open_session(server) as session:
        yield FeedbackClient(session, TEST_ENV)


def person(server: ServerProcess, name: str) -> PageClient:
    page = PageClient(server.web_url)
    page.call("POST", "/api/login", {"name": name, "token": TOKEN})
    return page


class Asking(threading.Thread):
    """A query waiting for people in the background; ``reply`` once answered."""

    def __init__(self, client: FeedbackClient, query: p.Query, answerer: str) -> None:
        super().__init__(daemon=True)
        self.client, self.query, self.answerer = client, query, answerer
        self.reply: p.Reply | p.ErrorReply | None = None
        self.start()

    def run(self) -> None:
        self.reply = self.client.ask(self.query, self.answerer, timeout=120)

    def result(self) -> p.Reply | p.ErrorReply:
        self.join(timeout=120)
        assert self.reply is not None, "no reply"
        return self.reply


def take(page: PageClient) -> dict:  # type: ignore[type-arg]
    deadline = time.monotonic() + 30
    while (task := page.call("POST", "/api/next", {})["task"]) is None:
        assert time.monotonic() < deadline, "no task appeared"
        time.sleep(0.1)
    return task  # type: ignore[no-any-return]


def test_status_lists_only_the_types_asked_of_people(client: FeedbackClient, segments: list[p.Segment]) -> None:
    status = client.status("lab-people")
    assert status is not None and status.feedback_types == (FeedbackType.RATING, FeedbackType.COMPARISON)
    assert status.details["people"] is True and str(status.details["web"]).startswith("http://127.0.0.1:")
    reply = client.ask(p.DescriptionQuery("other-1", TEST_ENV, segments=(segments[0],)), "lab-people")
    assert isinstance(reply, p.ErrorReply) and reply.code is ErrorCode.UNSUPPORTED_TYPE
    assert "rating, comparison" in reply.message and "oracle-server" in reply.message


def test_the_page_needs_a_name_and_the_token(server: ServerProcess) -> None:
    anonymous = PageClient(server.web_url)
    assert anonymous.status_of("GET", "/api/queue")[0] == 401
    status, body = anonymous.status_of("POST", "/api/login", {"name": "ada", "token": "wrong"})
    assert status == 401 and "token" in body["detail"]
    status, body = anonymous.status_of("POST", "/api/login", {"name": "not a name", "token": TOKEN})
    assert status == 400 and "name" in body["detail"]
    ada = person(server, "ada")
    queue = ada.call("GET", "/api/queue")
    assert queue["me"] == "ada" and "Hop forward" in queue["goal"], "people see what good behaviour is"
    status, body = ada.status_of("POST", "/api/next", {"types": ["rating"], "padding": "x" * 100_000})
    assert status == 413 and "at most" in body["detail"]
    status, body = ada.status_of("POST", "/api/next", {"types": ["ratings"]})
    assert status == 400 and "unknown feedback type" in body["detail"]
    assert b"labelling" in anonymous.call("GET", "/")  # the login page itself is open


def test_one_person_per_query_and_leases_that_lapse(
    server: ServerProcess, client: FeedbackClient, segments: list[p.Segment]
) -> None:
    asking = Asking(client, p.RatingQuery("lease-1", TEST_ENV, segments=(segments[0], segments[1])), "lab-people")
    ada, bob = person(server, "ada"), person(server, "bob")
    task = take(ada)
    assert task["type"] == "rating" and len(task["items"]) == 2
    assert bob.call("POST", "/api/next", {})["task"] is None, "nobody else gets a leased query"
    status, body = bob.status_of("GET", f"/api/tasks/{task['task_id']}")
    assert status == 403 and "ada" in body["detail"]
    ada.call("POST", f"/api/tasks/{task['task_id']}/items/0", {"answer": 3, "client_seconds": 1.25})
    time.sleep(LEASE_S + 0.5)
    again = take(bob)
    assert again["task_id"] == task["task_id"] and again["next_item"] == 1, "back in the queue, ada's answer kept"
    status, _ = ada.status_of("POST", f"/api/tasks/{task['task_id']}/items/1", {"answer": 4})
    assert status == 403
    bob.call("POST", f"/api/tasks/{task['task_id']}/items/1", {"answer": None})  # can't tell
    reply = asking.result()
    assert isinstance(reply, p.RatingReply) and reply.ratings == (3, None)
    queue = bob.call("GET", "/api/queue")
    assert queue["answered_by"] == {"ada": 1, "bob": 1} and queue["expired_leases"] >= 1


def test_answers_are_checked_before_they_count(
    server: ServerProcess, client: FeedbackClient, segments: list[p.Segment]
) -> None:
    asking = Asking(client, p.ComparisonQuery("check-1", TEST_ENV, pairs=((segments[0], segments[1]),)), "lab-people")
    cy = person(server, "cy")
    task = take(cy)
    path = f"/api/tasks/{task['task_id']}/items/0"
    for bad, words in (("better", "first, second or equal"), (1, "first, second or equal")):
        status, body = cy.status_of("POST", path, {"answer": bad})
        assert status == 400 and words in body["detail"], body
    status, body = cy.status_of("POST", f"/api/tasks/{task['task_id']}/items/3", {"answer": "first"})
    assert status == 400 and "does not exist" in body["detail"]
    status, body = cy.status_of("POST", path + "/drive", {"action": 1})
    assert status == 400 and "keyboard" in body["detail"]
    cy.call("POST", path, {"answer": "second"})
    reply = asking.result()
    assert isinstance(reply, p.ComparisonReply) and reply.preferences == (p.Preference.SECOND,)


def test_every_answer_is_logged_with_who_and_how_long(server: ServerProcess) -> None:
    path = server.workdir / "state" / TEST_ENV / "labels.sqlite"
    rows = (
        sqlite3.connect(path).execute("SELECT query_id, person, item, seconds, client_seconds FROM answers").fetchall()
    )
    lease = [r for r in rows if r[0] == "lease-1"]
    assert [(r[1], r[2]) for r in lease] == [("ada", 0), ("bob", 1)]
    assert lease[0][4] == 1.25 and all(r[3] >= 0 for r in lease)


def test_queries_waiting_at_shutdown_get_overloaded(tmp_path: Path, segments: list[p.Segment]) -> None:
    server = start_labelling_server(tmp_path, "lab-stop", expert_dir=None, args=("--types", "rating"))
    try:
        wait_ready(server)
        with open_session(server) as session:
            client = FeedbackClient(session, TEST_ENV)
            asking = Asking(client, p.RatingQuery("stop-1", TEST_ENV, segments=(segments[0],)), "lab-stop")
            deadline = time.monotonic() + 30
            while PageClient(server.web_url).status_of("GET", "/api/queue")[0] != 401 or not _waiting(client):
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert stop_server(server) == 0
            reply = asking.result()
    finally:
        if server.process.poll() is None:
            stop_server(server)
    assert isinstance(reply, p.ErrorReply) and reply.code is ErrorCode.OVERLOADED
    assert "shutting down" in reply.message


def _waiting(client: FeedbackClient) -> bool:
    status = client.status("lab-stop")
    return status is not None and status.details.get("open_tasks") == 1
