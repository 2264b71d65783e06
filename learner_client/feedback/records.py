"""Every query sent and every answer received, in an SQLite file in the run directory.

A resumed run reloads its answers instead of asking again, and re-sends the queries that were
pending when it stopped (under the same ids: the simulated oracle draws its noise from the query
id, so it answers them as before). Payloads are stored as the protocol's own msgpack bytes, so
``export`` writes a dataset any protocol client can read.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import msgpack

from protocol import FeedbackRecord, FeedbackType, Query, Reply, decode, encode
from protocol.kinds import asked_items

_SCHEMA = """
CREATE TABLE IF NOT EXISTS queries (
    query_id TEXT PRIMARY KEY,
    feedback_type TEXT NOT NULL,
    items INTEGER NOT NULL,
    origin TEXT NOT NULL,
    status TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL,
    answered_at REAL,
    answerer TEXT,
    latency_s REAL,
    error TEXT,
    query BLOB NOT NULL,
    reply BLOB
);
CREATE INDEX IF NOT EXISTS queries_status ON queries (status);
"""


class QueryStatus(StrEnum):
    PENDING = "pending"
    ANSWERED = "answered"
    FAILED = "failed"


class Origin(StrEnum):
    OWN = "own"
    """Asked by this run."""
    SHARED = "shared"
    """Asked by another learner, seen on ``feedback/*``."""


@dataclass(frozen=True)
class Answered:
    query: Query
    reply: Reply
    origin: Origin


class FeedbackStore:
    """The run's query log. Thread-safe: one connection, serialised by a lock.

    Args:
        path: the SQLite file (created with its tables if missing).
    """

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def add_query(self, query: Query, items: int, origin: Origin = Origin.OWN) -> None:
        """Log a query before it is sent (a crash after sending finds it pending)."""
        with self._lock:
            self._db.execute(
                "INSERT OR IGNORE INTO queries (query_id, feedback_type, items, origin, status, created_at, query)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    query.query_id,
                    query.feedback_type.value,
                    items,
                    origin.value,
                    QueryStatus.PENDING,
                    time.time(),
                    encode(query),
                ),
            )

    def attempted(self, query_id: str, error: str | None = None) -> None:
        with self._lock:
            self._db.execute(
                "UPDATE queries SET attempts = attempts + 1, error = ? WHERE query_id = ?", (error, query_id)
            )

    def answered(self, reply: Reply, latency_s: float) -> bool:
        """Record the answer to a pending query; False if it had one already (a duplicate)."""
        with self._lock:
            cursor = self._db.execute(
                "UPDATE queries SET status = ?, answered_at = ?, answerer = ?, latency_s = ?, reply = ?, error = NULL"
                " WHERE query_id = ? AND status != ?",
                (
                    QueryStatus.ANSWERED,
                    time.time(),
                    reply.answerer,
                    latency_s,
                    encode(reply),
                    reply.query_id,
                    QueryStatus.ANSWERED,
                ),
            )
            return cursor.rowcount == 1

    def failed(self, query_id: str, error: str) -> bool:
        """Mark a pending query failed; False if it was not pending (answered meanwhile)."""
        with self._lock:
            cursor = self._db.execute(
                "UPDATE queries SET status = ?, error = ? WHERE query_id = ? AND status = ?",
                (QueryStatus.FAILED, error, query_id, QueryStatus.PENDING),
            )
            return cursor.rowcount == 1

    def add_shared(self, record: FeedbackRecord) -> bool:
        """Store another learner's answered query seen on ``feedback/*``; False if known already."""
        with self._lock:
            cursor = self._db.execute(
                "INSERT OR IGNORE INTO queries (query_id, feedback_type, items, origin, status, created_at,"
                " answered_at, answerer, latency_s, query, reply) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    record.query.query_id,
                    record.query.feedback_type.value,
                    item_count(record.query),
                    Origin.SHARED.value,
                    QueryStatus.ANSWERED,
                    record.answered_at,
                    record.answered_at,
                    record.reply.answerer,
                    record.latency_s,
                    encode(record.query),
                    encode(record.reply),
                ),
            )
            return cursor.rowcount == 1

    def attempts(self, query_id: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT attempts FROM queries WHERE query_id = ?", (query_id,)).fetchone()
        return int(row[0]) if row else 0

    def created_at(self, query_id: str) -> float | None:
        """When the query was first logged (seconds since the epoch; its deadline counts from it)."""
        with self._lock:
            row = self._db.execute("SELECT created_at FROM queries WHERE query_id = ?", (query_id,)).fetchone()
        return float(row[0]) if row else None

    def last_error(self, query_id: str) -> str | None:
        """Why the query's latest ask got no answer (None: no failed ask, or not logged)."""
        with self._lock:
            row = self._db.execute("SELECT error FROM queries WHERE query_id = ?", (query_id,)).fetchone()
        return str(row[0]) if row and row[0] is not None else None

    def status_of(self, query_id: str) -> QueryStatus | None:
        with self._lock:
            row = self._db.execute("SELECT status FROM queries WHERE query_id = ?", (query_id,)).fetchone()
        return QueryStatus(row[0]) if row else None

    def pending(self) -> list[Query]:
        """Own queries sent but never answered, oldest first (to re-send on resume)."""
        with self._lock:  # rowid (insertion order) breaks ties of the clock, here and below
            rows = self._db.execute(
                "SELECT query FROM queries WHERE status = ? AND origin = ? ORDER BY created_at, rowid",
                (QueryStatus.PENDING, Origin.OWN),
            ).fetchall()
        return [_decode_query(row[0]) for row in rows]

    def answers(self) -> Iterator[Answered]:
        """Every answered query, in the order the answers arrived."""
        with self._lock:
            rows = self._db.execute(
                "SELECT query, reply, origin FROM queries WHERE status = ? ORDER BY answered_at, rowid",
                (QueryStatus.ANSWERED,),
            ).fetchall()
        for query, reply, origin in rows:
            yield Answered(_decode_query(query), _decode_reply(reply), Origin(origin))

    def counts(self) -> dict[tuple[FeedbackType, QueryStatus], int]:
        """Items per (type, status) of this run's own queries."""
        with self._lock:
            rows = self._db.execute(
                "SELECT feedback_type, status, SUM(items) FROM queries WHERE origin = ? GROUP BY feedback_type, status",
                (Origin.OWN,),
            ).fetchall()
        return {(FeedbackType(t), QueryStatus(s)): int(n) for t, s, n in rows}

    def export(self, path: Path) -> int:
        """Write every answered query as a stream of msgpack ``FeedbackRecord`` messages (the
        protocol's own format: ``protocol.decode`` reads each); return how many."""
        n = 0
        with self._lock:
            rows = self._db.execute(
                "SELECT query, reply, answered_at, latency_s FROM queries WHERE status = ? ORDER BY answered_at, rowid",
                (QueryStatus.ANSWERED,),
            ).fetchall()
        with path.open("wb") as out:
            for query, reply, answered_at, latency_s in rows:
                q = _decode_query(query)
                record = FeedbackRecord(q.env_id, q, _decode_reply(reply), float(answered_at), float(latency_s or 0.0))
                out.write(encode(record))
                n += 1
        return n


def read_export(path: Path) -> Iterator[FeedbackRecord]:
    """The records of an ``export`` file, one by one (each message's own bytes, decoded)."""
    data = path.read_bytes()
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    start = 0
    while start < len(data):
        try:
            unpacker.skip()  # only to find where this message ends
        except msgpack.OutOfData:  # a truncated tail, as the streaming reader before
            return
        end = unpacker.tell()
        record = decode(data[start:end])
        if not isinstance(record, FeedbackRecord):
            raise ValueError(f"{path} holds a {type(record).__name__}, not feedback records")
        yield record
        start = end


def item_count(query: Query) -> int:
    """Items in a query (segments, pairs or start states)."""
    return len(asked_items(query))


def _decode_query(data: bytes) -> Query:
    message = decode(data)
    return message  # type: ignore[return-value]


def _decode_reply(data: bytes) -> Reply:
    message = decode(data)
    return message  # type: ignore[return-value]
