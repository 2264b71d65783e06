"""Sending queries without ever blocking training, and hearing every answer on ``feedback/*``.

``submit`` logs a query and returns at once. Worker threads find an answerer (liveliness and
status, cached), ask it, and retry with capped backoff, always under the query's own id, so an
oracle that is absent or restarts, for any length of time, costs only latency: a query is failed
(its budget given back) only when its deadline passes, on an error reply that asking again cannot
mend, or when answerers keep failing on it (internal errors). An answerer coming up wakes every
waiting query at once. Answers go to the trainer's inbox.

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

from learner_client.config import QUERY_DEADLINE_S
from learner_client.feedback.records import FeedbackStore, Origin, QueryStatus
from network.asker import FeedbackClient, NoAnswererError
from network.trust import TrustedAnswerers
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
FAULTS = {ErrorCode.INTERNAL}
"""Retryable error replies that count against ``DispatchConfig.max_attempts``: an answerer that
keeps failing on one query may be failing because of it. Overload is the answerer's state, not the
query's: it is retried until the deadline, as absence is."""
MAX_DOUBLINGS = 20
"""Doublings of the backoff at most (past the cap it no longer matters; 2**n must stay a float)."""

AnswerSink = Callable[[Query, Reply], None]


@dataclass(frozen=True)
class DispatchConfig:
    timeout_s: float = 60.0
    """How long one ask waits for its reply (a person may take minutes: raise it for them)."""
    deadline_s: float = QUERY_DEADLINE_S
    """How long a query is asked again, under its id, while it gets no answer, counted from when it
    was first logged (a resumed run keeps counting); then it is failed and its budget given back
    (inf: never). No answerer, timeouts and overload are retried until then, however many asks."""
    max_attempts: int = 5
    """Asks of one query that answerers fail with an internal error, a reply to another query or
    one that does not decode, before the query is failed (it is likely at fault itself)."""
    backoff_s: float = 1.0
    """Wait before the first retry, doubled after each, up to ``max_backoff_s``."""
    max_backoff_s: float = 30.0
    """The longest wait between two asks of a query (an answerer coming up wakes it sooner)."""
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
    refused_records: int = 0
    """``feedback/*`` records from answerers not trusted (``--answerers``), not used."""


class QueryDispatcher:
    """Asks the answerers of ``env_id`` in the background.

    Args:
        session: an open Zenoh session (the caller closes it, after ``close`` here).
        env_id: the environment.
        store: the run's query log.
        on_answer: receives every answer (own, recovered or shared), once per query id.
        namespace: the deployment's key prefix.
        share: also use feedback other learners asked for on this environment.
        config: timeouts, the deadline, retries, workers.
        asker: this learner's name towards answerers (their fair shares are per asker).
        trusted: the answerers believed (``network.trust``): no other is asked, and replies and
            ``feedback/*`` records from others are refused and logged. None: any.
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
        asker: str | None = None,
        trusted: TrustedAnswerers | None = None,
    ) -> None:
        self.client = FeedbackClient(session, env_id, namespace, asker=asker, trusted=trusted)
        self.trusted = trusted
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
        self._entry_of: dict[str, int] = {}  # query id -> order of its one live queue entry (others are stale)
        self._waiting: dict[str, Query] = {}  # backing off before another ask: woken by an answerer coming up
        self._deadline_of: dict[str, float] = {}  # query id -> wall-clock time it fails at
        self._faults: dict[str, int] = {}  # query id -> asks answerers failed (see FAULTS)
        self._refused_from: set[str] = set()  # untrusted answerers whose records were refused
        self._workers = [
            threading.Thread(target=self._work, name=f"query-worker-{i}", daemon=True) for i in range(config.workers)
        ]
        for worker in self._workers:
            worker.start()
        self._subscriber = session.declare_subscriber(self.client.keys.all_feedback(), self._on_record)
        self._answerers = self.client.watch_answerers(self._on_answerer)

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

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Stop the workers (queries still queued stay pending in the log) and the subscribers.

        Args:
            timeout_s: how long to wait for asks in flight; those still waiting after it are
                abandoned and stay pending (a resumed run re-sends them under their ids).
        """
        self._closed.set()
        for _ in self._workers:
            self._put(0.0, None)  # wakes a worker to exit
        deadline = time.monotonic() + timeout_s
        for worker in self._workers:
            worker.join(timeout=max(deadline - time.monotonic(), 0.0))
        self._answerers.undeclare()
        self._subscriber.undeclare()

    def _enqueue(self, query: Query, delay_s: float) -> None:
        with self._lock:
            self._in_flight.add(query.query_id)
        self._put(time.monotonic() + delay_s, query)

    def _put(self, due: float, query: Query | None) -> None:
        with self._lock:
            self._order += 1  # unique: entries never compare by their query
            if query is not None:  # a query's earlier entry, if any, goes stale
                self._entry_of[query.query_id] = self._order
            self._queue.put((due, self._order, query))

    def _work(self) -> None:
        while not self._closed.is_set():
            due, order, query = self._queue.get()
            if query is None or self._closed.is_set():
                return
            with self._lock:
                if self._entry_of.get(query.query_id) != order:
                    continue  # stale: the query was woken early, or is done
            wait = due - time.monotonic()
            if wait > 0:  # not due yet: put it back as it was and sleep a little (others may be due)
                self._queue.put((due, order, query))
                self._closed.wait(min(wait, 0.2))
                continue
            with self._lock:
                self._waiting.pop(query.query_id, None)
            try:
                self._ask(query)
            except Exception:  # a worker must survive anything: log, and retry the query later
                log.exception("asking %s failed unexpectedly", query.query_id)
                self._retry(query, "internal error in the dispatcher", fault=True)

    def _ask(self, query: Query) -> None:
        with self._lock:
            unlogged = self._unlogged.pop(query.query_id, None)
        if unlogged is not None:
            self.store.add_query(query, unlogged, Origin.OWN)
        if self.store.status_of(query.query_id) is QueryStatus.ANSWERED:  # recovered from feedback/*
            self._done(query.query_id)
            return
        left_s = self._deadline(query.query_id) - time.time()
        if left_s <= 0:
            last = self.store.last_error(query.query_id)
            self._fail(query, f"no answer within its deadline of {self.config.deadline_s:g} s"
                              + (f" (last: {last})" if last else ""))  # fmt: skip
            return
        try:
            answerer = self.client.pick(query.feedback_type, timeout=2.0, max_age_s=self.config.answerer_refresh_s)
            if self._closed.is_set():
                return  # stays pending in the log
            with self._lock:
                self.stats.sent += 1
            started = time.perf_counter()
            reply = self.client.ask(query, answerer, timeout=min(self.config.timeout_s, max(left_s, 1.0)))
        except (NoAnswererError, TimeoutError, zenoh.ZError) as error:  # type: ignore[misc]
            self.client.forget()  # nobody there (or gone mid-ask): look again, and ask until the deadline
            self._retry(query, f"{type(error).__name__}: {error}", fault=False)
        except ProtocolError as error:  # a reply that does not decode
            self._retry(query, f"{type(error).__name__}: {error}", fault=True)
        else:
            self._reply(query, reply, time.perf_counter() - started)

    def _reply(self, query: Query, reply: Reply | ErrorReply, latency_s: float) -> None:
        if isinstance(reply, ErrorReply):
            error = f"{reply.code.value}: {reply.message}"
            with self._lock:
                self.stats.errors[reply.code.value] = self.stats.errors.get(reply.code.value, 0) + 1
            if reply.code not in RETRYABLE:
                self._fail(query, error)  # asking again cannot mend it
            else:
                self._retry(query, error, fault=reply.code in FAULTS)
        elif reply.query_id != query.query_id:
            self._retry(query, f"the reply is for query {reply.query_id!r}, not {query.query_id!r}", fault=True)
        else:
            self._accept(query, reply, latency_s)

    def _deadline(self, query_id: str) -> float:
        """When the query fails if still unanswered (wall clock: its log entry outlives this run)."""
        with self._lock:
            deadline = self._deadline_of.get(query_id)
        if deadline is None:
            deadline = (self.store.created_at(query_id) or time.time()) + self.config.deadline_s
            with self._lock:
                self._deadline_of[query_id] = deadline
        return deadline

    def _retry(self, query: Query, error: str, fault: bool) -> None:
        """Ask again after a backoff, or fail the query once answerers have failed on it too often."""
        self.store.attempted(query.query_id, error)
        with self._lock:
            faults = self._faults[query.query_id] = self._faults.get(query.query_id, 0) + int(fault)
        if fault and faults >= self.config.max_attempts:
            self._fail(query, f"{error} (answerers failed {faults} asks of it)")
            return
        attempts = self.store.attempts(query.query_id)
        backoff = self.config.backoff_s * 2.0 ** min(attempts - 1, MAX_DOUBLINGS)
        left_s = self._deadline(query.query_id) - time.time()  # fail on time, not a whole backoff late
        with self._lock:
            self.stats.retried += 1
        self._enqueue(query, delay_s=max(min(backoff, self.config.max_backoff_s, left_s), 0.0))
        with self._lock:  # after its entry: a wake-up from now on makes that entry stale
            self._waiting[query.query_id] = query

    def _on_answerer(self, answerer: str) -> None:
        """An answerer came up (runs on a Zenoh thread: quick): ask every waiting query now."""
        if self._closed.is_set():
            return
        with self._lock:
            waiting, self._waiting = list(self._waiting.values()), {}
        if waiting:
            log.info("answerer %s is up: asking %d waiting queries again", answerer, len(waiting))
        for query in waiting:
            self._put(time.monotonic(), query)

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
            for per_query in (self._entry_of, self._waiting, self._deadline_of, self._faults):
                per_query.pop(query_id, None)

    def _refused_record(self, record: FeedbackRecord) -> None:
        """A record from an answerer not trusted: counted, and logged once per answerer."""
        with self._lock:
            self.stats.refused_records += 1
            first = record.reply.answerer not in self._refused_from
            self._refused_from.add(record.reply.answerer)
        if first:
            log.warning("refused feedback records from %s: not a trusted answerer (%s)",
                        record.reply.answerer, self.trusted)  # fmt: skip

    def _on_record(self, sample: zenoh.Sample) -> None:
        """A ``FeedbackRecord`` on ``feedback/*`` (runs on a Zenoh thread: quick, never raises)."""
        if self._closed.is_set():  # the store may be closed under a late record
            return
        try:
            record = decode(sample.payload.to_bytes())
            if not isinstance(record, FeedbackRecord) or record.env_id != self.env_id:
                return
            if self.trusted is not None and not self.trusted.admits_id(record.reply.answerer):
                self._refused_record(record)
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
