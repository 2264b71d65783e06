"""The queue of queries waiting for people: one person per query, leases that expire, and a log.

A query (with all its items) is leased to one person at a time, and a person holds one query at a
time. A lease lapses ``lease_timeout_s`` after the person's last answer, or ``heartbeat_timeout_s``
after the last request of their page (the page sends a heartbeat while it is open, so a closed or
crashed browser frees its query in under a minute); the query then goes back to the queue with the
answers given so far, and the next person continues it. Only the holder of a lease may answer it.

An answer given as undoable can be taken back by its person within ``undo_window_s``, while it is
still their last answer. The last answer of a query is therefore held that long before the asker
gets the reply (or until the person answers something else, or the server stops): an undo never
races a reply already sent, so the asker gets each query's answers exactly once.

Every answer is logged with who gave it and how long it took (``LabelLog``).
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from labelling_server.label_log import LabelLog
from protocol import FeedbackType

_PERSON = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


class BoardError(Exception):
    """A request that cannot be honoured: HTTP ``status``, a message for people, and a ``code`` for
    programs."""

    def __init__(self, status: int, message: str, code: str = "bad_request") -> None:
        super().__init__(message)
        self.status, self.message, self.code = status, message, code


class NotYourLease(BoardError):
    """A request about a task leased to someone else, or to nobody (HTTP 403; nothing changes)."""

    def __init__(self, message: str) -> None:
        super().__init__(403, message, code="not_your_lease")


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
    log_id: int = 0
    """Its row in the label log."""


@dataclass
class Lease:
    person: str
    since: float
    expires: float
    """Lapses then (``lease_timeout_s`` after the last answer)..."""
    seen: float
    """...or ``heartbeat_timeout_s`` after this, the holder's last request."""


@dataclass
class Task:
    """A query waiting for people.

    Attributes:
        view: what the page shows, per item (JSON).
        private: what the answerer keeps per item to build the reply (rollouts, clusters, drives).
        done: resolved with every item's answer once the last item is answered (and its undo
            window has passed).
        held_until: while every item is answered but the last answer may still be undone: when
            the reply goes out (monotonic seconds).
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
    lapsed_from: str | None = None
    """Whose lease lapsed last, while nobody took the task since: that person may go on with it."""
    held_until: float | None = None
    hold: int = 0
    """Counts holds, so that the timer of an undone hold does nothing."""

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
            "held": self.held_until is not None,
        }


@dataclass
class _LastAnswer:
    """A person's last undoable answer, until ``until`` (monotonic seconds)."""

    task: Task
    index: int
    until: float


class TaskBoard:
    """Tasks waiting for people, oldest first (thread-safe).

    Args:
        lease_timeout_s: a leased task with no answer for this long goes back to the queue.
        log: where answers are logged.
        heartbeat_timeout_s: a leased task with no request from its holder's page for this long
            goes back to the queue (None: only ``lease_timeout_s`` counts).
        undo_window_s: how long an undoable answer may be taken back; a task's last answer is held
            that long before the asker gets it (0: no undo).
    """

    def __init__(
        self,
        lease_timeout_s: float,
        log: LabelLog,
        heartbeat_timeout_s: float | None = None,
        undo_window_s: float = 0.0,
    ) -> None:
        self.lease_timeout_s = lease_timeout_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.undo_window_s = undo_window_s
        self.log = log
        self._lock = threading.Lock()
        self._open: dict[str, Task] = {}
        self._by_query: dict[tuple[FeedbackType, str], Task] = {}
        self._last: dict[str, _LastAnswer] = {}
        self._timers: dict[str, threading.Timer] = {}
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
        """The task ``person`` holds if it is of ``types``, else lease them the oldest free one of
        ``types``. A held task of another type goes back to the queue (its answers kept): a person
        works on one task at a time, and one they turned away from should not wait for its lease."""
        check_person(person)
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            for task in self._open.values():
                if task.lease is not None and task.lease.person == person:
                    if types is None or task.feedback_type in types:
                        task.lease.seen = now
                        return task
                    task.lease = None
            for task in self._open.values():
                if task.lease is None and task.next_item is not None and (types is None or task.feedback_type in types):
                    self._lease(task, person, now)
                    return task
        return None

    def get(self, task_id: str, person: str) -> Task:
        """The task ``person`` holds (also a heartbeat: the lease stays while the page asks).

        Raises:
            NotYourLease: it is leased to someone else, or free (take tasks with ``take``), unless
                ``person``'s own lease lapsed and nobody took it since: then they go on with it.
        """
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            return self._held(task_id, person, now)

    def answer(
        self, task_id: str, person: str, index: int, value: Any, client_seconds: float | None, undoable: bool = False
    ) -> bool:
        """Record ``value`` (validated by the caller) for item ``index``; True when the task is done
        (every item answered; held for the undo window first if ``undoable``)."""
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            task = self._held(task_id, person, now)
            if not 0 <= index < len(task.answers):
                raise BoardError(400, f"item {index} does not exist: the task has {len(task.answers)} items")
            if task.answers[index] is not None:
                raise BoardError(409, f"item {index} is answered already")
            answer = ItemAnswer(value, person, now - task.item_given_at, client_seconds)
            answer.log_id = self.log.add(task, index, answer)  # under the lock: an undo finds its row
            task.answers[index] = answer
            task.item_given_at = now
            task.lease = Lease(person, task.lease.since if task.lease else now, now + self.lease_timeout_s, now)
            self.answered_items[task.feedback_type.value] += 1
            self.answered_by[person] += 1
            settled = self._settle_last_of(person)  # a new answer makes the previous one final
            undo = undoable and self.undo_window_s > 0
            if undo:
                self._last[person] = _LastAnswer(task, index, now + self.undo_window_s)
            finished = task.next_item is None
            if finished and undo:
                self._hold(task, now)
            elif finished:
                self._close(task)
                settled.append(task)
        self._deliver(settled)
        return finished

    def undo(self, task_id: str, person: str, index: int) -> Task:
        """Take back ``person``'s last answer (item ``index`` of ``task_id``) within the undo window:
        the item is open again and the task leased to them (any other task they held goes back).

        Raises:
            NotYourLease: the item was answered by someone else, or the task is with someone else now.
            BoardError: 404 once the answer has gone to the asker; 409 for an answer that is not
                the person's last, or older than the window.
        """
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            task = self._open.get(task_id)
            if task is None:
                raise BoardError(404, f"task {task_id} is closed: its answers went to the learner", code="too_late")
            if task.lease is not None and task.lease.person != person:
                raise NotYourLease(f"task {task_id} is leased to {task.lease.person}, not to you")
            answer = task.answers[index] if 0 <= index < len(task.answers) else None
            if answer is None:
                raise BoardError(409, f"item {index} of task {task_id} has no answer to undo", code="nothing_to_undo")
            if answer.person != person:
                raise NotYourLease(f"item {index} of task {task_id} was answered by {answer.person}, not by you")
            last = self._last.get(person)
            if last is None or last.task is not task or last.index != index or last.until < now:
                raise BoardError(
                    409, f"only your last answer can be undone, within {self.undo_window_s:g} s", code="too_late"
                )
            del self._last[person]
            task.answers[index] = None
            task.held_until = None
            task.hold += 1  # a timer of this hold that fires anyway does nothing
            self._cancel_timer(task)
            self._lease(task, person, now)
            for counts, key in ((self.answered_items, task.feedback_type.value), (self.answered_by, person)):
                counts[key] -= 1
                if counts[key] <= 0:
                    del counts[key]
            self.log.mark_undone(answer.log_id)
            return task

    def release(self, task_id: str, person: str) -> None:
        """Give a task back to the queue (its answers so far are kept)."""
        with self._lock:
            task = self._held(task_id, person, time.monotonic())
            task.lease = None

    def cancel_all(self, error: Exception) -> None:
        """At shutdown: send every held task's answers (they are complete), fail the other open
        tasks with ``error``."""
        with self._lock:
            tasks = list(self._open.values())
            held = [t for t in tasks if t.held_until is not None]
            for task in tasks:
                self._cancel_timer(task)
                self._close(task)
            self._last.clear()
        self._deliver(held)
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
            waiting: Counter[str] = Counter(
                t.feedback_type.value for t in self._open.values() if t.lease is None and t.held_until is None
            )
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
            raise BoardError(404, f"task {task_id} is not open (answered, cancelled or unknown)", code="not_open")
        if task.held_until is not None:
            raise BoardError(409, f"task {task_id} is answered; it goes to the learner shortly", code="answered")
        lease = task.lease
        if lease is None and task.lapsed_from == person:  # nobody took it since: the same person goes on
            lease = self._lease(task, person, now)
        elif lease is None:
            raise NotYourLease(f"task {task_id} is not leased to you: take the next task from the queue")
        elif lease.person != person:
            raise NotYourLease(f"task {task_id} is leased to {lease.person}, not to you")
        lease.seen = now
        return task

    def _lease(self, task: Task, person: str, now: float) -> Lease:
        for other in self._open.values():  # one task per person
            if other.lease is not None and other.lease.person == person and other is not task:
                other.lease = None
        task.lease = Lease(person, now, now + self.lease_timeout_s, now)
        task.lapsed_from = None
        task.item_given_at = now
        return task.lease

    def _expire(self, now: float) -> None:
        silent_since = now - (self.heartbeat_timeout_s if self.heartbeat_timeout_s is not None else float("inf"))
        for task in self._open.values():
            lease = task.lease
            if lease is not None and (lease.expires < now or lease.seen < silent_since):
                task.lease, task.lapsed_from = None, lease.person
                self.expired_leases += 1

    def _hold(self, task: Task, now: float) -> None:
        """Keep a finished task from the asker for the undo window (a timer settles it)."""
        task.lease = None
        task.held_until = now + self.undo_window_s
        task.hold += 1
        timer = threading.Timer(self.undo_window_s, self._settle_hold, (task, task.hold))
        timer.daemon = True
        self._timers[task.task_id] = timer
        timer.start()

    def _settle_hold(self, task: Task, hold: int) -> None:
        with self._lock:
            if task.held_until is None or task.hold != hold:  # undone (and maybe held again) since
                return
            self._timers.pop(task.task_id, None)
            self._close(task)
            for person in [p for p, last in self._last.items() if last.task is task]:
                del self._last[person]
        self._deliver([task])

    def _settle_last_of(self, person: str) -> list[Task]:
        """Close the task held for ``person``'s last answer, if any (to deliver after the lock)."""
        last = self._last.pop(person, None)
        if last is None or last.task.held_until is None:
            return []
        self._cancel_timer(last.task)
        self._close(last.task)
        return [last.task]

    def _cancel_timer(self, task: Task) -> None:
        timer = self._timers.pop(task.task_id, None)
        if timer is not None:
            timer.cancel()

    def _close(self, task: Task) -> None:
        task.held_until = None
        self._open.pop(task.task_id, None)
        self._by_query.pop((task.feedback_type, task.query_id), None)

    @staticmethod
    def _deliver(tasks: list[Task]) -> None:
        """Give each closed task's answers to its asker (outside the lock)."""
        for task in tasks:
            if not task.done.done():
                task.done.set_result([a for a in task.answers if a is not None])
