"""The queue of queries waiting for people: one person per query, leases that expire, and a log.

A query (with all its items) is leased to one person at a time. A lease lasts ``lease_timeout_s``
from the person's last answer; after that the query goes back to the queue with the answers given
so far, and the next person continues it. Every answer is logged with who gave it and how long it
took (SQLite, one row per item), which is data a field study needs.
"""

from __future__ import annotations

import itertools
import json
import re
import sqlite3
import threading
import time
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import FeedbackType

_PERSON = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


class BoardError(Exception):
    """A request about a task that cannot be honoured (HTTP ``status`` and a message for people)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status, self.message = status, message


def check_person(name: object) -> str:
    """A labeller's name: 1-64 letters, digits, ``_ . -``."""
    if not isinstance(name, str) or not _PERSON.fullmatch(name):
        raise BoardError(400, "a name is 1-64 letters, digits, _ . or -")
    return name


@dataclass
class ItemAnswer:
    """One item's answer: ``value`` is what the page sent (None: skipped, "can't tell")."""

    value: Any
    person: str
    seconds: float
    """From the item being given to the person (lease or previous answer) to this answer."""
    client_seconds: float | None
    """The page's own measure: from the item being shown to the answer."""


@dataclass
class Lease:
    person: str
    since: float
    expires: float


@dataclass
class Task:
    """A query waiting for people.

    Attributes:
        view: what the page shows, per item (JSON).
        private: what the answerer keeps per item to build the reply (rollouts, clusters, drives).
        done: resolved with every item's answer once the last item is answered.
    """

    task_id: str
    feedback_type: FeedbackType
    query_id: str
    view: list[dict[str, Any]]
    private: list[dict[str, Any]]
    created_at: float = field(default_factory=time.time)
    answers: list[ItemAnswer | None] = field(default_factory=list)
    lease: Lease | None = None
    done: Future[list[ItemAnswer]] = field(default_factory=Future)
    item_given_at: float = 0.0

    def __post_init__(self) -> None:
        self.answers = [None] * len(self.view)

    @property
    def next_item(self) -> int | None:
        return next((i for i, a in enumerate(self.answers) if a is None), None)

    def summary(self, now: float) -> dict[str, Any]:
        return {
            "task_id": self.task_id,
            "type": self.feedback_type.value,
            "items": len(self.view),
            "answered": sum(a is not None for a in self.answers),
            "waiting_s": round(now - self.created_at, 1),
            "leased_by": self.lease.person if self.lease else None,
        }


class LabelLog:
    """Every answered item, with who answered and how long it took (SQLite, thread-safe)."""

    def __init__(self, path: Path | None) -> None:
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(":memory:" if path is None else str(path), check_same_thread=False)
        self._lock = threading.Lock()
        with self._lock, self._db:
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS answers (task_id TEXT, query_id TEXT, feedback_type TEXT, item INTEGER, "
                "person TEXT, answer TEXT, skipped INTEGER, answered_at REAL, seconds REAL, client_seconds REAL)"
            )

    def add(self, task: Task, index: int, answer: ItemAnswer) -> None:
        row = (
            task.task_id,
            task.query_id,
            task.feedback_type.value,
            index,
            answer.person,
            json.dumps(answer.value),
            int(answer.value is None),
            time.time(),
            answer.seconds,
            answer.client_seconds,
        )
        with self._lock, self._db:
            self._db.execute("INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", row)

    def rows(self) -> list[dict[str, Any]]:
        with self._lock:
            cursor = self._db.execute("SELECT * FROM answers ORDER BY rowid")
            names = [d[0] for d in cursor.description]
            return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]

    def close(self) -> None:
        with self._lock:
            self._db.close()


class TaskBoard:
    """Tasks waiting for people, oldest first (thread-safe).

    Args:
        lease_timeout_s: a leased task with no answer for this long goes back to the queue.
        log: where answers are logged.
    """

    def __init__(self, lease_timeout_s: float, log: LabelLog) -> None:
        self.lease_timeout_s = lease_timeout_s
        self.log = log
        self._lock = threading.Lock()
        self._open: dict[str, Task] = {}
        self._by_query: dict[tuple[FeedbackType, str], Task] = {}
        self._ids = itertools.count(1)
        self.answered_items: Counter[str] = Counter()
        self.answered_by: Counter[str] = Counter()
        self.expired_leases = 0

    def new_task_id(self) -> str:
        return f"t{next(self._ids)}"

    def add(self, task: Task) -> Task:
        """Queue ``task``; if a task for the same query is open (the asker re-sent it after a
        timeout), return that one instead."""
        key = (task.feedback_type, task.query_id)
        with self._lock:
            existing = self._by_query.get(key)
            if existing is not None:
                return existing
            self._open[task.task_id] = task
            self._by_query[key] = task
            return task

    def find(self, feedback_type: FeedbackType, query_id: str) -> Task | None:
        with self._lock:
            return self._by_query.get((feedback_type, query_id))

    def take(self, person: str, types: set[FeedbackType] | None = None) -> Task | None:
        """The task ``person`` holds, else lease them the oldest free one (of ``types``)."""
        check_person(person)
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            for task in self._open.values():
                if task.lease is not None and task.lease.person == person:
                    return task
            for task in self._open.values():
                if task.lease is None and (types is None or task.feedback_type in types):
                    task.lease = Lease(person, now, now + self.lease_timeout_s)
                    task.item_given_at = now
                    return task
        return None

    def get(self, task_id: str, person: str) -> Task:
        """The task ``person`` holds (re-leased to them if their lease lapsed and nobody took it)."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            return self._held(task_id, person, now)

    def answer(self, task_id: str, person: str, index: int, value: Any, client_seconds: float | None) -> bool:
        """Record ``value`` (validated by the caller) for item ``index``; True when the task is done."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            task = self._held(task_id, person, now)
            if not 0 <= index < len(task.answers):
                raise BoardError(400, f"item {index} does not exist: the task has {len(task.answers)} items")
            if task.answers[index] is not None:
                raise BoardError(409, f"item {index} is answered already")
            answer = ItemAnswer(value, person, now - task.item_given_at, client_seconds)
            task.answers[index] = answer
            task.item_given_at = now
            task.lease = Lease(person, task.lease.since if task.lease else now, now + self.lease_timeout_s)
            self.answered_items[task.feedback_type.value] += 1
            self.answered_by[person] += 1
            finished = task.next_item is None
            if finished:
                self._close(task)
        self.log.add(task, index, answer)
        if finished:
            task.done.set_result([a for a in task.answers if a is not None])
        return finished

    def release(self, task_id: str, person: str) -> None:
        """Give a task back to the queue (its answers so far are kept)."""
        with self._lock:
            task = self._held(task_id, person, time.monotonic())
            task.lease = None

    def cancel_all(self, error: Exception) -> None:
        """Fail every open task with ``error`` (at shutdown)."""
        with self._lock:
            tasks = list(self._open.values())
            for task in tasks:
                self._close(task)
        for task in tasks:
            if not task.done.done():
                task.done.set_exception(error)

    def snapshot(self, person: str | None = None) -> dict[str, Any]:
        """The queue view: open tasks, counts per type and per person."""
        now = time.monotonic()
        wall = time.time()
        with self._lock:
            self._expire(now)
            tasks = [t.summary(wall) for t in self._open.values()]
            waiting: Counter[str] = Counter(t.feedback_type.value for t in self._open.values() if t.lease is None)
            return {
                "tasks": tasks,
                "waiting": dict(waiting),
                "answered": dict(self.answered_items),
                "answered_by": dict(self.answered_by),
                "mine": self.answered_by.get(person, 0) if person else 0,
                "expired_leases": self.expired_leases,
            }

    # --- under the lock -------------------------------------------------------------------------

    def _held(self, task_id: str, person: str, now: float) -> Task:
        task = self._open.get(task_id)
        if task is None:
            raise BoardError(404, f"task {task_id} is not open (answered, cancelled or unknown)")
        if task.lease is None:  # it lapsed and nobody took it since: the same person goes on
            task.lease = Lease(person, now, now + self.lease_timeout_s)
            task.item_given_at = now
        elif task.lease.person != person:
            raise BoardError(409, f"task {task_id} is with {task.lease.person} now")
        return task

    def _expire(self, now: float) -> None:
        for task in self._open.values():
            if task.lease is not None and task.lease.expires < now:
                task.lease = None
                self.expired_leases += 1

    def _close(self, task: Task) -> None:
        self._open.pop(task.task_id, None)
        self._by_query.pop((task.feedback_type, task.query_id), None)
