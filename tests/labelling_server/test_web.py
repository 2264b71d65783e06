"""The web app's identities: signed sessions that cannot be made by hand, per-person logins, leases
only their holder may touch (403, nothing changed), and answers recorded under the right name;
then heartbeats, the release beacon and undo over HTTP."""

from __future__ import annotations

import base64
import json
import time
from typing import TYPE_CHECKING

import pytest
from starlette.testclient import TestClient

from labelling_server.access import Access
from labelling_server.board import TaskBoard
from labelling_server.label_log import LabelLog
from protocol import FeedbackType

if TYPE_CHECKING:  # the fixture's type only; test modules share code through fixtures
    from tests.labelling_server.conftest import Lab

COOKIE = "labelling_session"


def logged_in(lab: Lab, name: str = "ada") -> TestClient:
    client = TestClient(lab.app())
    body = {"name": "ada", "password": lab.ada_password} if name == "ada" else {"invite": lab.bob_invite}
    assert client.post("/api/login", json=body).json() == {"name": name}
    return client


def test_people_log_in_with_a_password_or_their_invite_link(lab: Lab) -> None:
    client = TestClient(lab.app())
    assert client.get("/api/access").json() == {"mode": "labellers"}
    assert client.get("/api/queue").status_code == 401
    wrong = client.post("/api/login", json={"name": "ada", "password": "not hers at all"})
    assert wrong.status_code == 401 and wrong.json()["code"] == "not_logged_in"
    assert client.post("/api/login", json={"name": "bob"}).status_code == 401, "a name alone is not enough"
    assert client.post("/api/login", json={"invite": "made-up"}).status_code == 401
    ada, bob = logged_in(lab, "ada"), logged_in(lab, "bob")
    assert ada.get("/api/queue").json()["me"] == "ada" and bob.get("/api/queue").json()["me"] == "bob"
    again = ada.post("/api/login", json={"name": "ada", "password": lab.ada_password})
    assert "httponly" in again.headers["set-cookie"] and "samesite=strict" in again.headers["set-cookie"]
    ada.post("/api/logout")
    assert ada.get("/api/queue").status_code == 401


def test_a_hand_made_or_altered_cookie_is_refused(lab: Lab) -> None:
    genuine = logged_in(lab, "bob").cookies[COOKIE]
    payload, _, signature = genuine.partition(".")
    renamed = base64.b64encode(json.dumps({"name": "ada", "credentials": "x"}).encode()).decode()
    for cookies in (
        {"labeller": "ada"},  # the old unsigned cookie
        {COOKIE: renamed},  # unsigned
        {COOKIE: f"{renamed}.{signature}"},  # bob's signature on another payload
        {COOKIE: genuine[:-3] + "abc"},
    ):
        forger = TestClient(lab.app())
        forger.cookies.update(cookies)
        assert forger.get("/api/queue").status_code == 401, cookies
    other_key = TestClient(lab.app(secret="z" * 64))
    other_key.cookies[COOKIE] = genuine
    assert other_key.get("/api/queue").status_code == 401, "signed with another server's key"
    restarted = TestClient(lab.app())
    restarted.cookies[COOKIE] = genuine
    assert restarted.get("/api/queue").json()["me"] == "bob", "the same key after a restart: still logged in"
    assert payload


def test_another_persons_lease_is_refused_and_nothing_changes(lab: Lab) -> None:
    task = lab.add("q1", items=2)
    ada, bob = logged_in(lab, "ada"), logged_in(lab, "bob")
    assert ada.post("/api/next", json={}).json()["task"]["task_id"] == task.task_id
    base = f"/api/tasks/{task.task_id}"
    for method, path, body in (
        ("POST", f"{base}/items/0", {"answer": 5}),
        ("GET", base, None),
        ("POST", f"{base}/heartbeat", None),
        ("POST", f"{base}/release", None),
        ("POST", f"{base}/items/0/drive", {"action": 1}),
    ):
        response = bob.request(method, path, json=body)
        assert response.status_code == 403, (path, response.text)
        assert response.json()["code"] == "not_your_lease" and "ada" in response.json()["detail"]
    assert task.answers == [None, None] and task.lease is not None and task.lease.person == "ada"
    assert lab.board.log.rows() == []
    assert ada.post(f"{base}/items/0", json={"answer": 5, "client_seconds": 1.0}).json()["done"] is False
    rows = lab.board.log.rows()
    assert [(r["person"], r["answer"]) for r in rows] == [("ada", "5")], "recorded under the session's name"
    for index in (0, 1):
        assert bob.post(f"{base}/items/{index}/undo").status_code == 403
    assert task.answers[0] is not None


def test_removing_a_person_ends_their_session(lab: Lab) -> None:
    bob = logged_in(lab, "bob")
    text = lab.labellers_path.read_text()
    time.sleep(0.01)
    lab.labellers_path.write_text(text[: text.index('[labellers."bob"]')])
    response = bob.get("/api/queue")
    assert response.status_code == 401 and "no longer valid" in response.json()["detail"]


@pytest.mark.parametrize("token", [None, "s3cret"])
def test_without_a_file_people_name_themselves(lab: Lab, token: str | None) -> None:
    lab.access = Access(token=token)
    client = TestClient(lab.app())
    assert client.get("/api/access").json() == {"mode": "token" if token else "open"}
    if token:
        assert client.post("/api/login", json={"name": "cy", "token": "guess"}).status_code == 401
    assert client.post("/api/login", json={"name": "cy", "token": token}).json() == {"name": "cy"}
    assert client.get("/api/queue").json()["me"] == "cy"
    assert client.post("/api/login", json={"name": "not a name"}).status_code == 400


def test_the_page_answers_undoes_and_gives_back_over_http(lab: Lab) -> None:
    task, other = lab.add("q1", items=1), lab.add("q2", items=1)
    ada = logged_in(lab, "ada")
    taken = ada.post("/api/next", json={}).json()["task"]
    assert taken["heartbeat_s"] == 0.5 and taken["task_id"] == task.task_id
    assert ada.post(f"/api/tasks/{task.task_id}/heartbeat").status_code == 200
    result = ada.post(f"/api/tasks/{task.task_id}/items/0", json={"answer": 4, "undoable": True}).json()
    assert result == {"done": True, "next_item": None, "undo_s": 3.0}
    assert not task.done.done(), "held for the undo window"
    assert ada.post("/api/next", json={}).json()["task"]["task_id"] == other.task_id
    undone = ada.post(f"/api/tasks/{task.task_id}/items/0/undo").json()
    assert undone["task_id"] == task.task_id and undone["next_item"] == 0 and other.lease is None
    assert ada.post(f"/api/tasks/{task.task_id}/items/0", json={"answer": 9}).json()["undo_s"] == 0.0
    assert [a.value for a in task.done.result(timeout=1)] == [9]
    late = ada.post(f"/api/tasks/{task.task_id}/items/0/undo")
    assert late.status_code == 404 and late.json()["code"] == "too_late"
    ada.post("/api/next", json={})
    beacon = ada.post(f"/api/tasks/{other.task_id}/release", content=b"")  # what sendBeacon sends
    assert beacon.status_code == 200 and other.lease is None


def test_the_next_task_honours_the_type_chosen(lab: Lab) -> None:
    rating, comparison = lab.add("q1"), lab.add("q2", kind=FeedbackType.COMPARISON)
    ada = logged_in(lab, "ada")
    assert ada.post("/api/next", json={}).json()["task"]["task_id"] == rating.task_id
    chosen = ada.post("/api/next", json={"types": ["comparison"]}).json()["task"]
    assert chosen["task_id"] == comparison.task_id and rating.lease is None


def test_the_board_defaults_keep_old_callers_working() -> None:
    board = TaskBoard(1.0, LabelLog(None))
    assert board.heartbeat_timeout_s is None and board.undo_window_s == 0.0
