"""An answerer as a Zenoh service: queryables per feedback type, feedback publication, status.

The answerer is the simulated oracle (``oracle_server.oracle.Oracle``) or anything else with the
same four members (``Answerer``), such as the labelling server's people.

Zenoh runs the callbacks of one queryable one at a time, so the callback only admits the query
(or answers ``overloaded`` when ``max_pending`` are queued) and hands it to a thread pool; the
threads decode, ask the ``Oracle`` (whose simulation runs in worker processes), reply, and
publish the ``FeedbackRecord``. Shutdown is ordered: stop taking queries, finish those in flight,
close the session, stop the workers.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sys
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol, cast

import numpy as np
import zenoh

from common import work
from network.memory import AnswerMemory
from network.zenoh_config import MSGPACK, zenoh_config
from protocol import (
    DEFAULT_NAMESPACE,
    QUERY_TYPES,
    AnswerError,
    AnswererStatus,
    DecodeError,
    ErrorCode,
    ErrorReply,
    FeedbackRecord,
    FeedbackType,
    Keys,
    ProtocolError,
    Query,
    Reply,
    ValidationError,
    decode,
    encode,
)
from protocol.codec import peek_query_id
from protocol.limits import MAX_STRING_LENGTH
from protocol.messages import check_id

log = logging.getLogger(__name__)

PUBLISHED_MEMORY = 4096
"""Recent replies remembered so that one sent again is not published twice."""


@dataclass(frozen=True)
class ServiceConfig:
    """How an answerer (the oracle, the labelling server) joins the Zenoh network."""

    answerer_id: str
    """This process's id: the last chunk of its keys and the ``answerer`` of its replies."""
    namespace: str = DEFAULT_NAMESPACE
    """Prefix of every key (separates deployments on one network)."""
    mode: str | None = "peer"
    """Zenoh mode: ``peer``, ``client`` (of a router) or ``router`` (None: ``zenoh_config_file``'s)."""
    listen: tuple[str, ...] | None = ("tcp/127.0.0.1:7447",)
    """Endpoints to listen on (loopback by default; None: ``zenoh_config_file``'s)."""
    connect: tuple[str, ...] | None = ()
    """Endpoints to connect to, e.g. a router (None: ``zenoh_config_file``'s)."""
    zenoh_config_file: str | None = None
    """Zenoh's own JSON5 configuration (TLS, authentication, access control), under the above."""

    max_pending: int = 64
    """Queries queued or in progress before new ones are answered ``overloaded``."""
    n_threads: int = 8
    """Threads that answer queries (they wait on the worker processes, so more than the cores)."""
    status_period_s: float = 30.0
    """How often the rating window and clusters are persisted."""
    switch_interval_s: float = 0.001
    """The interpreter's thread switch interval while serving (``sys.setswitchinterval``; Python's
    default is 0.005). A thread that needs the interpreter while another computes (a k-means
    update, a publication) waits up to this long for it; 1 ms keeps that wait below a Zenoh round
    trip."""

    def zenoh(self) -> zenoh.Config:
        """The configuration of this answerer's Zenoh session (``zenoh_config``'s layers)."""
        return zenoh_config(self.mode, self.listen, self.connect, self.zenoh_config_file)


class ServiceStats:
    """Counts and latencies of answered queries, per feedback type (thread-safe)."""

    def __init__(self, window: int = 1000) -> None:
        self._lock = threading.Lock()
        self._latencies: dict[str, deque[float]] = {t.value: deque(maxlen=window) for t in FeedbackType}
        self.replies: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.records_published = 0
        """Feedback records put on ``feedback/<type>``."""
        self.records_unheard = 0
        """Replies whose record was not built: nobody subscribed to their ``feedback/<type>``."""

    def record(self, feedback_type: FeedbackType, latency_s: float, error: ErrorCode | None) -> None:
        with self._lock:
            if error is None:
                self.replies[feedback_type.value] += 1
                self._latencies[feedback_type.value].append(latency_s)
            else:
                self.errors[error.value] += 1

    def summary(self) -> dict[str, Any]:
        with self._lock:
            latency = {
                t: {"p50_ms": float(np.percentile(v, 50) * 1e3), "p99_ms": float(np.percentile(v, 99) * 1e3)}
                for t, v in self._latencies.items()
                if v
            }
            return {
                "replies": dict(self.replies),
                "errors": dict(self.errors),
                "latency": latency,
                "records_published": self.records_published,
                "records_unheard": self.records_unheard,
            }

    def count_record(self, *, published: bool) -> None:
        with self._lock:
            if published:
                self.records_published += 1
            else:
                self.records_unheard += 1


class Answerer(Protocol):
    """What the service needs of whoever answers: the simulated oracle, or people."""

    @property
    def env_id(self) -> str: ...

    @property
    def feedback_types(self) -> tuple[FeedbackType, ...]:
        """The types it answers now (listed in the status)."""
        ...

    def answer(self, query: Query) -> Reply:
        """Answer (this may block a pool thread for as long as the answer takes), or raise
        ``AnswerError`` with the code of the error reply."""
        ...

    def status(self) -> dict[str, object]:
        """Numbers and strings for the status key's ``details``."""
        ...


class AnswererService:
    """Serves an ``Answerer`` on a Zenoh session.

    Args:
        answerer: answers the queries.
        config: keys, queue bound and threads.
    """

    def __init__(self, answerer: Answerer, config: ServiceConfig) -> None:
        self.answerer = answerer
        self.config = config
        self.keys = Keys(config.namespace)
        self.env_id = answerer.env_id
        self.stats = ServiceStats()
        self.started_at = time.time()
        self._threads = ThreadPoolExecutor(max_workers=config.n_threads, thread_name_prefix="answer")
        self._pending = 0
        self._pending_by_asker: dict[str, int] = {}
        self._pending_lock = threading.Lock()
        self._entities: list[Any] = []
        self._publishers: dict[FeedbackType, zenoh.Publisher] = {}
        self.memory: AnswerMemory[tuple[Reply, float]] = AnswerMemory()
        """Replies by query: the same query sent again gets the same reply (``network.memory``)."""
        # Replies published lately: a query sent again (its asker lost the reply) gets the same
        # reply again, which is not published twice.
        self._published: OrderedDict[tuple[str, str, bytes], None] = OrderedDict()
        self._published_lock = threading.Lock()

    def start(self, session: zenoh.Session) -> None:
        """Declare publishers, queryables, the status key and the liveliness token (last: once it is
        visible, the answerer is ready). Sets the process's thread switch interval (see
        ``ServiceConfig.switch_interval_s``)."""
        sys.setswitchinterval(self.config.switch_interval_s)
        aid = self.config.answerer_id
        # Every type gets a queryable, so a type the answerer cannot serve (no experts, not asked of
        # people) gets a clear error reply; the status lists only the types it serves.
        for feedback_type in FeedbackType:
            self._publishers[feedback_type] = session.declare_publisher(
                self.keys.feedback(feedback_type), encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._entities.append(
                session.declare_queryable(
                    self.keys.query(self.env_id, feedback_type, aid),
                    self._admitter(feedback_type),
                    complete=True,
                )
            )
        self._entities.append(
            session.declare_queryable(self.keys.status(self.env_id, aid), self._on_status, complete=True)
        )
        self._entities.append(session.liveliness().declare_token(self.keys.alive(self.env_id, aid)))

    def stop(self) -> None:
        """Stop taking queries, then finish those in flight."""
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()
        self._threads.shutdown(wait=True)
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()

    # --- callbacks (Zenoh's threads: admit and hand over, nothing more) -------------------------

    def _admitter(self, feedback_type: FeedbackType) -> Callable[[zenoh.Query], None]:
        return lambda query: self._admit(feedback_type, query)

    def _admit(self, feedback_type: FeedbackType, query: zenoh.Query) -> None:
        received = time.perf_counter()
        asker = asker_of(query)
        refusal = self._take_slot(asker)
        if refusal is not None:
            self._reply_error(query, _peek_id(query), feedback_type, ErrorCode.OVERLOADED, refusal, received)
            return
        try:
            self._threads.submit(self._serve, feedback_type, query, received, asker)
        except RuntimeError:  # the pool is shut down: we are stopping
            self._release(asker)
            self._reply_error(
                query, _peek_id(query), feedback_type, ErrorCode.OVERLOADED, "the oracle is shutting down", received
            )

    def _take_slot(self, asker: str) -> str | None:
        """Admit a query of ``asker`` into the queue, or say why not.

        Fair share: while the queue is full, each asker may hold at most ``max_pending`` divided
        by the askers with queries pending (at least one). Without it, whoever retried fastest won
        the freed slots: under overload some queries were refused 30 times in a row while others
        got through.
        """
        with self._pending_lock:
            held = self._pending_by_asker.get(asker, 0)
            askers = len(self._pending_by_asker) + (0 if held else 1)
            share = max(1, self.config.max_pending // askers)
            if self._pending >= self.config.max_pending:
                return f"queue full (limit {self.config.max_pending} pending queries); retry later or elsewhere"
            if held >= share and self._pending >= self.config.max_pending // 2:
                return (
                    f"this asker holds {held} of the {self.config.max_pending} query slots, its fair share while "
                    f"{askers} askers wait; retry when some are answered"
                )
            self._pending += 1
            self._pending_by_asker[asker] = held + 1
            return None

    def _on_status(self, query: zenoh.Query) -> None:
        with query:
            status = AnswererStatus(
                answerer=self.config.answerer_id,
                env_id=self.env_id,
                feedback_types=self.answerer.feedback_types,
                started_at=self.started_at,
                details={
                    **self.answerer.status(),
                    **self.stats.summary(),
                    "pending": self._pending,
                    "answers_remembered": self.memory.remembered,
                },
            )
            # On its own key, never the asker's (a wildcard): Zenoh consolidates replies by key, so
            # a wildcard get over several answerers would keep one of them.
            key = self.keys.status(self.env_id, self.config.answerer_id)
            if _parameter(query, "format") == "json":  # for generic Zenoh tools (z_get) and dashboards
                query.reply(key, status_json(status), encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply(key, encode(status), encoding=MSGPACK)

    # --- answering (pool threads) ---------------------------------------------------------------

    def _serve(self, feedback_type: FeedbackType, query: zenoh.Query, received: float, asker: str) -> None:
        query_id: str | None = None
        released = False
        started = time.perf_counter()
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            message = decode(payload)
            query_id = getattr(message, "query_id", None)
            expected = QUERY_TYPES[feedback_type]
            if not isinstance(message, expected):
                raise DecodeError(
                    f"the {feedback_type.value} key takes {expected.__name__}, got {type(message).__name__}",
                    code=ErrorCode.UNSUPPORTED_TYPE,
                )
            asked = cast(Query, message)
            answer_started = time.perf_counter()
            remembered = self.memory.key(feedback_type.value, asked.query_id, payload)
            with work.job(asker, asked.query_id):  # its queued simulation is dropped when it ends
                (reply, encode_s), data = self.memory.answer(remembered, lambda: self._answer(asked))
            encoded = time.perf_counter()
            answered = max(answer_started, encoded - encode_s)  # a remembered reply: no encoding now
            latency = encoded - received
            self.stats.record(feedback_type, latency, None)
            # Free the slot before the asker can see the reply, so its next query finds it free.
            self._release(asker)
            released = True
            self._send(
                query,
                feedback_type,
                data,
                # Diagnostics for askers (docs/protocol.md § 1): where the server's time went.
                answer_s=answered - answer_started,
                queued_s=started - received,
                decode_s=answer_started - started,
                encode_s=encoded - answered,
            )
            # Nobody subscribed to feedback/<type>: Zenoh would drop the record, so don't build it
            # (its encoding would compete with the reply's delivery for the cores).
            listened = self._has_listeners(feedback_type)
            if not listened:
                self.stats.count_record(published=False)
            publish = listened and self._first_publication(feedback_type, asked.query_id, data)
        except ProtocolError as error:  # the asker's: a DecodeError, or an AnswerError the answerer raised
            code, text = error.code, error.message
            self._fail(query, error.query_id or query_id, feedback_type, code, text, received, asker, released)
            return
        except Exception as error:  # any other failure is ours: log it, answer, keep serving
            cause = error.cause if isinstance(error, _Internal) else error
            log.error("internal error answering a %s query", feedback_type.value, exc_info=cause)
            text = f"internal error ({type(cause).__name__}: {cause}); logged by the answerer"
            self._fail(query, query_id, feedback_type, ErrorCode.INTERNAL, text, received, asker, released)
            return
        if not publish:
            return
        record = FeedbackRecord(
            env_id=self.env_id, query=asked, reply=reply, answered_at=time.time(), latency_s=latency
        )
        self._publish(feedback_type, record)

    def _answer(self, query: Query) -> tuple[tuple[Reply, float], bytes]:
        """The answerer's reply with the seconds its encoding took, and the encoding.

        Only an ``AnswerError`` the answerer raises is the asker's fault. Any other failure, a
        protocol one included (a reply that does not validate or encode because the answerer's own
        state went bad, e.g. a NaN cluster reward), is the answerer's: ``_Internal``, so that it is
        answered ``internal`` and logged, never ``bad_request``, which askers take as final.
        """
        try:
            reply = self.answerer.answer(query)
            answered = time.perf_counter()
            data = encode(reply)
            return (reply, time.perf_counter() - answered), data
        except AnswerError:
            raise
        except Exception as error:
            raise _Internal(error) from error

    def _has_listeners(self, feedback_type: FeedbackType) -> bool:
        publisher = self._publishers.get(feedback_type)
        # The stubs say bool; zenoh 1.10 returns a MatchingStatus whose `matching` is the bool.
        status: Any = publisher.matching_status if publisher is not None else None
        return bool(getattr(status, "matching", status))

    def _first_publication(self, feedback_type: FeedbackType, query_id: str, reply: bytes) -> bool:
        key = (feedback_type.value, query_id, hashlib.sha1(reply).digest())
        with self._published_lock:
            if key in self._published:
                return False
            self._published[key] = None
            while len(self._published) > PUBLISHED_MEMORY:
                self._published.popitem(last=False)
            return True

    def _own_key(self, feedback_type: FeedbackType) -> str:
        """Where replies about ``feedback_type`` go: this answerer's own query key, not the asker's
        key expression (with a wildcard in it, replies of several answerers would share one key
        and Zenoh's default consolidation would drop all but one)."""
        return self.keys.query(self.env_id, feedback_type, self.config.answerer_id)

    def _send(self, query: zenoh.Query, feedback_type: FeedbackType, data: bytes, **timings: float) -> None:
        """Send the final reply. An asker that gave up (a person took longer than its timeout) does
        not lose the answer: it is published on ``feedback/<type>`` all the same."""
        try:
            attachment = ";".join(f"{name}={seconds:.9f}" for name, seconds in timings.items()).encode()
            query.reply(self._own_key(feedback_type), data, encoding=MSGPACK, attachment=attachment)
        except Exception:  # a query past its timeout: the publication still carries the answer
            log.warning("could not send a reply (the asker may have timed out); it is still published", exc_info=True)
        finally:
            query.drop()  # the final reply goes out now, not after the publication below

    def _fail(
        self,
        query: zenoh.Query,
        query_id: str | None,
        feedback_type: FeedbackType,
        code: ErrorCode,
        message: str,
        received: float,
        asker: str,
        released: bool,
    ) -> None:
        if not released:
            self._release(asker)
        self._reply_error(query, query_id, feedback_type, code, message, received)

    def _publish(self, feedback_type: FeedbackType, record: FeedbackRecord) -> None:
        try:
            self._publishers[feedback_type].put(encode(record))
            self.stats.count_record(published=True)
        except Exception:  # the reply went out; a record too large or a closing session must not kill the thread
            log.exception("could not publish the %s record of %s", feedback_type.value, record.query.query_id)

    def _reply_error(
        self,
        query: zenoh.Query,
        query_id: str | None,
        feedback_type: FeedbackType,
        code: ErrorCode,
        message: str,
        received: float,
    ) -> None:
        """Send an error as the final reply of ``query``."""
        error = ErrorReply(query_id=_valid_id(query_id), answerer=self.config.answerer_id, code=code, message=message)
        self.stats.record(feedback_type, time.perf_counter() - received, code)
        try:
            query.reply(self._own_key(feedback_type), encode(error), encoding=MSGPACK)
        except Exception:  # the asker may be gone; nothing else to do
            log.warning("could not send a %s error reply", code.value, exc_info=True)
        finally:
            query.drop()

    def _release(self, asker: str) -> None:
        with self._pending_lock:
            self._pending -= 1
            left = self._pending_by_asker[asker] - 1
            if left:
                self._pending_by_asker[asker] = left
            else:
                del self._pending_by_asker[asker]


class _Internal(Exception):
    """A failure of the answerer's own state or code while answering (see ``_answer``)."""

    def __init__(self, cause: Exception) -> None:
        super().__init__(str(cause))
        self.cause = cause


def _parameter(query: zenoh.Query, name: str) -> str | None:
    """A parameter of the query's selector (``key?name=value``), if given."""
    try:
        value = query.parameters.get(name)
    except Exception:  # a selector Zenoh accepted but whose parameters do not parse
        return None
    return value[:MAX_STRING_LENGTH] if value else None


def asker_of(query: zenoh.Query) -> str:
    """Who asked: the ``asker`` parameter of the query's selector (``rlhf/query/...?asker=<id>``,
    ``docs/protocol.md`` § 1), or ``common.work.ANONYMOUS``. Fair shares are per asker."""
    return _parameter(query, "asker") or work.ANONYMOUS


def status_json(status: AnswererStatus) -> bytes:
    """The status as UTF-8 JSON (``?format=json``), the same fields as the msgpack message."""
    fields = {
        "kind": "status",
        "answerer": status.answerer,
        "env_id": status.env_id,
        "feedback_types": [t.value for t in status.feedback_types],
        "started_at": status.started_at,
        "details": status.details,
    }
    return json.dumps(fields, default=float).encode()


def _valid_id(query_id: str | None) -> str:
    """The query id to put in an error reply: the asker's if it is a valid id, else ``unknown``."""
    try:
        return check_id("query_id", query_id)
    except ValidationError:
        return "unknown"


def _peek_id(query: zenoh.Query) -> str | None:
    """The query id of a payload that is not decoded (an overloaded server answers without parsing)."""
    return peek_query_id(query.payload.to_bytes()) if query.payload is not None else None
