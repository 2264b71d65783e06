"""The board people take queries from: one person per query, leases that lapse (also without a
heartbeat), the type a person asks for, undo of the last answer, and the answer log."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from labelling_server.board import BoardError, NotYourLease, Task, TaskBoard
from labelling_server.label_log import LabelLog
from protocol import FeedbackType

UNDO_S = 0.4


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
    with pytest.raises(NotYourLease) as held:
        board.answer(first.task_id, "bob", 0, 5, None)
    assert (held.value.status, held.value.code) == (403, "not_your_lease") and "ada" in held.value.message
    assert first.answers == [None, None] and first.lease is not None and first.lease.person == "ada", "nothing changed"
    assert board.log.rows() == []
    for request in (lambda: board.get(first.task_id, "bob"), lambda: board.release(first.task_id, "bob")):
        with pytest.raises(NotYourLease):
            request()
    assert first.lease.person == "ada"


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


@pytest.fixture
def undo_board(tmp_path: Path) -> TaskBoard:
    return TaskBoard(lease_timeout_s=30, log=LabelLog(tmp_path / "labels.sqlite"), undo_window_s=UNDO_S)


def test_a_free_task_is_taken_from_the_queue_not_by_its_id(board: TaskBoard) -> None:
    t = task(board, "q1")
    with pytest.raises(NotYourLease, match="not leased to you"):
        board.answer(t.task_id, "ada", 0, 1, None)
    assert t.lease is None and t.answers == [None, None]


def test_the_type_a_person_asks_for_wins_over_the_task_they_hold(board: TaskBoard) -> None:
    rating, comparison = task(board, "q1"), task(board, "q2", kind=FeedbackType.COMPARISON)
    assert board.take("ada") is rating
    board.answer(rating.task_id, "ada", 0, 4, None)
    assert board.take("ada", {FeedbackType.COMPARISON}) is comparison, "the chosen type, not the held rating"
    assert rating.lease is None and rating.next_item == 1, "the rating went back to the queue with its answer"
    assert board.take("bob", {FeedbackType.RATING}) is rating
    assert board.take("ada", {FeedbackType.COMPARISON, FeedbackType.RATING}) is comparison, "held and of the types"


def test_a_person_holds_one_task_at_a_time(board: TaskBoard) -> None:
    first, second = task(board, "q1"), task(board, "q2", kind=FeedbackType.COMPARISON)
    assert board.take("ada", {FeedbackType.RATING}) is first
    assert board.take("ada", {FeedbackType.COMPARISON}) is second
    assert [t.task_id for t in (first, second) if t.lease is not None] == [second.task_id]


def test_a_silent_page_loses_its_task_but_its_person_goes_on_if_nobody_took_it(tmp_path: Path) -> None:
    board = TaskBoard(lease_timeout_s=30, log=LabelLog(None), heartbeat_timeout_s=0.3)
    t = task(board, "q1")
    assert board.take("ada") is t
    for _ in range(3):  # heartbeats keep it, well past the heartbeat timeout
        time.sleep(0.15)
        board.get(t.task_id, "ada")
    assert board.snapshot()["waiting"] == {}
    time.sleep(0.4)
    assert board.snapshot()["waiting"] == {"rating": 1} and board.snapshot()["expired_leases"] == 1
    assert board.get(t.task_id, "ada") is t and t.lease is not None, "ada came back before anyone took it"
    time.sleep(0.4)
    assert board.take("bob") is t, "a page that went quiet frees its task for others"
    with pytest.raises(NotYourLease):
        board.get(t.task_id, "ada")


def test_release_gives_the_task_to_the_next_person(board: TaskBoard) -> None:
    t = task(board, "q1")
    board.take("ada")
    board.answer(t.task_id, "ada", 0, 2, None)
    board.release(t.task_id, "ada")
    assert t.lease is None
    with pytest.raises(NotYourLease):
        board.get(t.task_id, "ada")  # given back on purpose: not hers to go on with
    assert board.take("bob") is t and t.next_item == 1


def test_the_last_answer_waits_for_the_undo_window_then_goes_once(undo_board: TaskBoard) -> None:
    t = task(undo_board, "q1", items=1)
    undo_board.take("ada")
    started = time.monotonic()
    assert undo_board.answer(t.task_id, "ada", 0, 6, None, undoable=True) is True
    assert not t.done.done(), "held for the undo window"
    assert undo_board.take("bob") is None, "a held task is nobody's to take"
    assert undo_board.find(FeedbackType.RATING, "q1") is t, "an asker re-sending it waits for the same answers"
    assert undo_board.snapshot()["tasks"][0]["held"] is True
    assert [a.value for a in t.done.result(timeout=5)] == [6]
    assert time.monotonic() - started >= UNDO_S * 0.9
    assert undo_board.find(FeedbackType.RATING, "q1") is None
    with pytest.raises(BoardError) as late:
        undo_board.undo(t.task_id, "ada", 0)
    assert late.value.status == 404


def test_undo_puts_the_task_back_to_its_person(undo_board: TaskBoard) -> None:
    t, other = task(undo_board, "q1", items=2), task(undo_board, "q2", items=1)
    undo_board.take("ada")
    undo_board.answer(t.task_id, "ada", 0, 3, None, undoable=True)
    undo_board.answer(t.task_id, "ada", 1, 9, None, undoable=True)
    assert undo_board.take("ada") is other, "the page takes the next task meanwhile"
    with pytest.raises(BoardError, match="only your last answer"):
        undo_board.undo(t.task_id, "ada", 0)
    with pytest.raises(NotYourLease, match="answered by ada"):
        undo_board.undo(t.task_id, "bob", 1)
    assert undo_board.undo(t.task_id, "ada", 1) is t
    assert t.next_item == 1 and t.lease is not None and t.lease.person == "ada"
    assert other.lease is None, "the task taken meanwhile went back to the queue"
    assert undo_board.snapshot()["answered_by"] == {"ada": 1}
    assert undo_board.answer(t.task_id, "ada", 1, 8, None, undoable=True) is True
    assert [a.value for a in t.done.result(timeout=5)] == [3, 8], "the asker gets the answer given after the undo"
    rows = undo_board.log.rows()
    assert [(r["answer"], r["undone"]) for r in rows] == [("3", 0), ("9", 1), ("8", 0)], "the log keeps the undone one"


def test_the_next_answer_makes_a_held_one_final_and_the_window_closes(undo_board: TaskBoard) -> None:
    first, second = task(undo_board, "q1", items=1), task(undo_board, "q2", items=1)
    undo_board.take("ada")
    undo_board.answer(first.task_id, "ada", 0, 5, None, undoable=True)
    undo_board.take("ada")
    undo_board.answer(second.task_id, "ada", 0, 6, None, undoable=True)
    assert [a.value for a in first.done.result(timeout=0.1)] == [5], "sent at once: it can no longer be undone"
    time.sleep(UNDO_S + 0.1)
    with pytest.raises(BoardError):
        undo_board.undo(second.task_id, "ada", 0)
    assert [a.value for a in second.done.result(timeout=1)] == [6]


def test_an_answer_not_sent_as_undoable_is_final_at_once(undo_board: TaskBoard) -> None:
    t = task(undo_board, "q1", items=1)
    undo_board.take("ada")
    undo_board.answer(t.task_id, "ada", 0, 2, None)
    assert [a.value for a in t.done.result(timeout=0.1)] == [2]


def test_shutdown_sends_held_answers(undo_board: TaskBoard) -> None:
    held, waiting = task(undo_board, "q1", items=1), task(undo_board, "q2", items=1)
    undo_board.take("ada")
    undo_board.answer(held.task_id, "ada", 0, 7, None, undoable=True)
    undo_board.cancel_all(RuntimeError("stopping"))
    assert [a.value for a in held.done.result(timeout=0.1)] == [7], "complete answers are not lost at a stop"
    with pytest.raises(RuntimeError):
        waiting.done.result(timeout=0.1)


def test_a_log_from_before_undo_gains_the_column(tmp_path: Path) -> None:
    path = tmp_path / "labels.sqlite"
    with sqlite3.connect(path) as db:
        db.execute(
            "CREATE TABLE answers (task_id TEXT, query_id TEXT, feedback_type TEXT, item INTEGER, person TEXT, "
            "answer TEXT, skipped INTEGER, answered_at REAL, seconds REAL, client_seconds REAL)"
        )
        db.execute("INSERT INTO answers VALUES ('t1', 'q', 'rating', 0, 'ada', '3', 0, 0, 1, NULL)")
    db.close()
    log = LabelLog(path)
    assert [(r["person"], r["undone"]) for r in log.rows()] == [("ada", 0)]
    log.close()
