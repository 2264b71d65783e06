"""Sending queries without ever blocking training, and hearing every answer on ``feedback/*``.

``submit`` logs a query and returns at once. Worker threads find an answerer (liveliness and
status, cached), ask it, and retry with backoff on timeouts, overload or no answerer, so an
oracle that is absent or restarts costs only latency. Answers go to the trainer's inbox.

The subscriber on ``feedback/*`` also catches answers whose direct reply was lost (a timeout on
our side, the answerer answered anyway) and, when sharing is on, feedback other learners on the
same environment asked for.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from learner_client.feedback.records import FeedbackStore, Origin, QueryStatus
from network.asker import FeedbackClient, NoAnswererError
from protocol import (
    DecodeError,
    ErrorCode,
    ErrorReply,
    FeedbackRecord,
    FeedbackType,
    Keys,
    ProtocolError,
    Query,
    Reply,
    decode,
)

log = logging.getLogger(__name__)

CLOSE_TIMEOUT_S = 5.0
"""How long ``close`` waits for asks in flight (a person may take minutes; the log keeps them pending)."""

RETRYABLE = {ErrorCode.OVERLOADED, ErrorCode.INTERNAL}
"""Error replies worth asking again (possibly another answerer); others mean the query is wrong."""

AnswerSink = Callable[[Query, Reply], None]


@dataclass(frozen=True)
class DispatchConfig:
    timeout_s: float = 60.0
    """How long one ask waits for its reply (a person may take minutes: raise it for them)."""
    max_attempts: int = 5
    """Asks per query before it is marked failed (its budget is given back)."""
    backoff_s: float = 1.0
    """Wait before the first retry, doubled after each (capped at 30 s)."""
    workers: int = 4
    answerer_refresh_s: float = 5.0


@dataclass
class DispatchStats:
    """Counts and latencies, for logging (read by the training loop; written by the workers)."""

    sent: int = 0
    answered: int = 0
    retried: int = 0
    failed: int = 0
    failed_items: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    latencies_s: list[float] = field(default_factory=list)
    shared: int = 0
    recovered: int = 0
    """Answers taken from ``feedback/*`` after the direct reply was lost."""


class QueryDispatcher:
    """Asks the answerers of ``env_id`` in the background.

    Args:
        session: an open Zenoh session (the caller closes it, after ``close`` here).
        env_id: the environment.
        store: the run's query log.
        on_answer: receives every answer (own, recovered or shared), once per query id.
        namespace: the deployment's key prefix.
        share: also use feedback other learners asked for on this environment.
        config: timeouts, retries, workers.
    """

    def __init__(
        self,
        session: zenoh.Session,
        env_id: str,
        store: FeedbackStore,
        on_answer: AnswerSink,
        namespace: str = Keys().namespace,
        share: bool = False,
        config: DispatchConfig = DispatchConfig(),
    ) -> None:
        self.client = FeedbackClient(session, env_id, namespace)
        self.env_id, self.store, self.on_answer, self.share, self.config = env_id, store, on_answer, share, config
        self.stats = DispatchStats()
        self._queue: queue.PriorityQueue[tuple[float, int, Query | None]] = queue.PriorityQueue()
        self._unlogged: dict[str, int] = {}  # submitted, not yet in the store: query id -> items
        self._items: dict[str, int] = {}
        self._failed_items_of: dict[str, int] = {}
        self._order = 0
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._in_flight: set[str] = set()
        self._workers = [
            threading.Thread(target=self._work, name=f"query-worker-{i}", daemon=True) for i in range(config.workers)
        ]
        for worker in self._workers:
            worker.start()
        self._subscriber = session.declare_subscriber(self.client.keys.all_feedback(), self._on_record)

    def submit(self, query: Query, items: int) -> None:
        """Queue ``query`` for sending; returns at once (a worker logs it before sending it)."""
        with self._lock:
            self._unlogged[query.query_id] = items
            self._items[query.query_id] = items
        self._enqueue(query, delay_s=0.0)

    def resend(self, query: Query, items: int) -> None:
        """Queue an already logged query again (pending at a resume)."""
        with self._lock:
            self._items[query.query_id] = items
        self._enqueue(query, delay_s=0.0)

    def pending(self) -> int:
        with self._lock:
            return len(self._in_flight)

    def close(self) -> None:
        """Stop the workers (queries still queued stay pending in the log) and the subscriber."""
        self._closed.set()
        for _ in self._workers:
            self._put(0.0, None)  # wakes a worker to exit
        deadline = time.monotonic() + CLOSE_TIMEOUT_S  # asks in flight are abandoned after it: they stay pending
        for worker in self._workers:
            worker.join(timeout=max(deadline - time.monotonic(), 0.0))
        self._subscriber.undeclare()

    def _enqueue(self, query: Query, delay_s: float) -> None:
        with self._lock:
            self._in_flight.add(query.query_id)
        self._put(time.monotonic() + delay_s, query)

    def _put(self, due: float, query: Query | None) -> None:
        with self._lock:
            self._order += 1  # unique: entries never compare by their query
            self._queue.put((due, self._order, query))

    def _work(self) -> None:
        while not self._closed.is_set():
            due, _, query = self._queue.get()
            if query is None or self._closed.is_set():
                return
            wait = due - time.monotonic()
            if wait > 0:  # not due yet: put it back and sleep a little (other queries may be due)
                self._put(due, query)
                self._closed.wait(min(wait, 0.2))
                continue
            try:
                self._ask(query)
            except Exception:  # a worker must survive anything: log, and retry the query later
                log.exception("asking %s failed unexpectedly", query.query_id)
                self._retry_or_fail(query, "internal error in the dispatcher")

    def _ask(self, query: Query) -> None:
        with self._lock:
            unlogged = self._unlogged.pop(query.query_id, None)
        if unlogged is not None:
            self.store.add_query(query, unlogged, Origin.OWN)
        if self.store.status_of(query.query_id) is QueryStatus.ANSWERED:  # recovered from feedback/*
            self._done(query.query_id)
            return
        attempt_error: str | None = None
        try:
            answerer = self.client.pick(query.feedback_type, timeout=2.0, max_age_s=self.config.answerer_refresh_s)
            if self._closed.is_set():
                return  # stays pending in the log
            with self._lock:
                self.stats.sent += 1
            started = time.perf_counter()
            reply = self.client.ask(query, answerer, timeout=self.config.timeout_s)
        except (NoAnswererError, TimeoutError) as error:
            attempt_error = f"{type(error).__name__}: {error}"
            self.client.forget()  # look again next time
        except (ProtocolError, zenoh.ZError) as error:  # type: ignore[misc]
            attempt_error = f"{type(error).__name__}: {error}"
        else:
            if isinstance(reply, ErrorReply):
                attempt_error = f"{reply.code.value}: {reply.message}"
                with self._lock:
                    self.stats.errors[reply.code.value] = self.stats.errors.get(reply.code.value, 0) + 1
                if reply.code not in RETRYABLE:
                    self._fail(query, attempt_error)
                    return
            elif reply.query_id != query.query_id:
                attempt_error = f"the reply is for query {reply.query_id!r}, not {query.query_id!r}"
            else:
                self._accept(query, reply, time.perf_counter() - started)
                return
        self._retry_or_fail(query, attempt_error)

    def _retry_or_fail(self, query: Query, attempt_error: str | None) -> None:
        self.store.attempted(query.query_id, attempt_error)
        attempts = self.store.attempts(query.query_id)
        if attempts >= self.config.max_attempts:
            self._fail(query, attempt_error or "no answer")
            return
        with self._lock:
            self.stats.retried += 1
        self._enqueue(query, delay_s=min(self.config.backoff_s * 2 ** (attempts - 1), 30.0))

    def served_types(self) -> set[FeedbackType]:
        """The types some live answerer serves now (answerer discovery is cached for
        ``answerer_refresh_s``; this may ask the network: never call it on the agent's thread)."""
        serving = self.client.serving(timeout=2.0, max_age_s=self.config.answerer_refresh_s)
        return {t for t, answerers in serving.items() if answerers}

    def _accept(self, query: Query, reply: Reply, latency_s: float) -> None:
        with self._lock:
            self.stats.latencies_s.append(latency_s)  # also when feedback/* delivered it first
        if self.store.answered(reply, latency_s):
            with self._lock:
                self.stats.answered += 1
            self.on_answer(query, reply)
        self._done(query.query_id)

    def _fail(self, query: Query, error: str) -> None:
        if self.store.failed(query.query_id, error):  # not if feedback/* delivered the answer meanwhile
            log.warning("query %s (%s) failed: %s", query.query_id, query.feedback_type.value, error)
            with self._lock:
                self.stats.failed += 1
                self.stats.failed_items += self._items.get(query.query_id, 0)
                self._failed_items_of[query.query_id] = self._items.get(query.query_id, 0)
        self._done(query.query_id)

    def _done(self, query_id: str) -> None:
        with self._lock:
            self._in_flight.discard(query_id)
            self._items.pop(query_id, None)

    def _on_record(self, sample: zenoh.Sample) -> None:
        """A ``FeedbackRecord`` on ``feedback/*`` (runs on a Zenoh thread: quick, never raises)."""
        try:
            record = decode(sample.payload.to_bytes())
            if not isinstance(record, FeedbackRecord) or record.env_id != self.env_id:
                return
            status = self.store.status_of(record.query.query_id)
            if status in (QueryStatus.PENDING, QueryStatus.FAILED):  # ours: its direct reply lost or late
                if self.store.answered(record.reply, record.latency_s):
                    with self._lock:
                        self.stats.answered += 1
                        self.stats.recovered += 1
                        if status is QueryStatus.FAILED:  # it counts against the budget again
                            self.stats.failed -= 1
                            self.stats.failed_items -= self._failed_items_of.pop(record.query.query_id, 0)
                    self.on_answer(record.query, record.reply)
            elif status is None and self.share and self.store.add_shared(record):
                with self._lock:
                    self.stats.shared += 1
                self.on_answer(record.query, record.reply)
        except (DecodeError, ProtocolError) as error:
            log.warning("ignored a malformed feedback record: %s", error)
        except Exception:  # never let a record kill Zenoh's callback thread
            log.exception("feedback record handling failed")
