"""The board people take queries from: one person per query, leases that lapse, and the answer log."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from labelling_server.board import BoardError, LabelLog, Task, TaskBoard
from protocol import FeedbackType


def task(board: TaskBoard, query_id: str, items: int = 2, kind: FeedbackType = FeedbackType.RATING) -> Task:
    return board.add(Task(board.new_task_id(), kind, query_id, [{} for _ in range(items)], [{} for _ in range(items)]))


@pytest.fixture
def board(tmp_path: Path) -> TaskBoard:
    return TaskBoard(lease_timeout_s=0.3, log=LabelLog(tmp_path / "labels.sqlite"))


def test_each_query_goes_to_one_person_oldest_first(board: TaskBoard) -> None:
    first, second = task(board, "q1"), task(board, "q2")
    assert board.take("ada") is first
    assert board.take("ada") is first, "a person holding a task gets it again"
    assert board.take("bob") is second
    assert board.take("cy") is None
    with pytest.raises(BoardError) as held:
        board.answer(first.task_id, "bob", 0, 5, None)
    assert held.value.status == 409 and "ada" in held.value.message


def test_a_resent_query_is_the_same_task(board: TaskBoard) -> None:
    original = task(board, "q1")
    assert task(board, "q1") is original
    assert board.find(FeedbackType.RATING, "q1") is original
    assert task(board, "q1", kind=FeedbackType.COMPARISON) is not original, "ids are per type"


def test_a_lapsed_lease_returns_the_task_with_its_answers(board: TaskBoard) -> None:
    t = task(board, "q1")
    assert board.take("ada") is t
    board.answer(t.task_id, "ada", 0, 3, 1.5)
    time.sleep(0.4)
    assert board.take("bob") is t, "back in the queue after the lease timeout"
    assert t.next_item == 1, "ada's answer is kept"
    with pytest.raises(BoardError):
        board.answer(t.task_id, "ada", 1, 4, None)
    assert board.answer(t.task_id, "bob", 1, 4, None) is True
    answers = t.done.result(timeout=1)
    assert [(a.value, a.person) for a in answers] == [(3, "ada"), (4, "bob")]
    assert board.snapshot()["expired_leases"] == 1
    rows = board.log.rows()
    assert [(r["person"], r["item"], r["answer"]) for r in rows] == [("ada", 0, "3"), ("bob", 1, "4")]
    assert rows[0]["client_seconds"] == 1.5 and all(r["seconds"] >= 0 for r in rows)


def test_answers_are_checked_and_skips_recorded(board: TaskBoard) -> None:
    t = task(board, "q1")
    board.take("ada")
    with pytest.raises(BoardError, match="item 5 does not exist"):
        board.answer(t.task_id, "ada", 5, 1, None)
    board.answer(t.task_id, "ada", 0, None, None)
    with pytest.raises(BoardError, match="answered already"):
        board.answer(t.task_id, "ada", 0, 2, None)
    board.answer(t.task_id, "ada", 1, 2, None)
    assert [a.value for a in t.done.result(timeout=1)] == [None, 2]
    assert board.log.rows()[0]["skipped"] == 1
    with pytest.raises(BoardError) as gone:
        board.get(t.task_id, "ada")
    assert gone.value.status == 404


def test_release_types_and_names(board: TaskBoard) -> None:
    rating, comparison = task(board, "q1"), task(board, "q2", kind=FeedbackType.COMPARISON)
    assert board.take("ada", {FeedbackType.COMPARISON}) is comparison
    board.release(comparison.task_id, "ada")
    assert board.take("bob", {FeedbackType.COMPARISON}) is comparison
    assert board.take("ada") is rating
    for bad in ("", "a b", "x" * 65, "semi;colon", 3):
        with pytest.raises(BoardError, match="name"):
            board.take(bad)  # type: ignore[arg-type]


def test_shutdown_fails_every_open_task(board: TaskBoard) -> None:
    t = task(board, "q1")
    board.cancel_all(RuntimeError("stopping"))
    with pytest.raises(RuntimeError, match="stopping"):
        t.done.result(timeout=1)
    assert board.take("ada") is None
