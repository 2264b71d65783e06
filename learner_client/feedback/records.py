"""Every query sent and every answer received, in an SQLite file in the run directory.

A resumed run reloads its answers instead of asking again, and re-sends the queries that were
pending when it stopped (under the same ids: the simulated oracle draws its noise from the query
id, so it answers them as before). Queries and replies are kept as the protocol's own msgpack bytes
(``queries.query``, ``queries.reply``: what a resumed run reads back); beside them, for plain SQL:

- ``labels``: one row per answered item, its label as columns (a rating, a preference...);
- ``recordings``: what only the learner knows of the segments it asked about (their true rewards,
  the observation after their last step), never sent;
- ``answerer_status``: each answerer's status as it was read (teacher settings, rating bins...).

``learner-client export`` writes all of it as Parquet (``learner_client.dataset``). The layout's
version is SQLite's ``user_version`` (``LAYOUT_VERSION``): opening an older file adds the new tables
and fills ``labels`` from the stored replies; ``queries`` stays as it was, so older code reads it.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from learner_client.feedback.answer_labels import item_labels
from learner_client.segments import RecordedSegment
from protocol import KINDS, AnswererStatus, Asked, FeedbackRecord, FeedbackType, Query, Reply, decode, encode
from protocol.kinds import asked_items

LAYOUT_VERSION = 1
"""Version of the database layout: 0 holds ``queries`` only (runs before labels were columns);
1 adds ``labels``, ``recordings`` and ``answerer_status``."""

_LAYOUT = (
    """CREATE TABLE IF NOT EXISTS queries (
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
    )""",
    "CREATE INDEX IF NOT EXISTS queries_status ON queries (status)",
    # One row per answered item; a column is NULL where the type has no such label (see ItemLabel).
    """CREATE TABLE IF NOT EXISTS labels (
        query_id TEXT NOT NULL,
        item INTEGER NOT NULL,
        feedback_type TEXT NOT NULL,
        skipped INTEGER NOT NULL,
        rating INTEGER,
        preference TEXT,
        found INTEGER,
        steps INTEGER,
        reward REAL,
        second_reward REAL,
        PRIMARY KEY (query_id, item)
    )""",
    # side: 1 for the second segment of a pair, else 0. Arrays as JSON (SQLite's json_* read them).
    """CREATE TABLE IF NOT EXISTS recordings (
        query_id TEXT NOT NULL,
        item INTEGER NOT NULL,
        side INTEGER NOT NULL,
        episode_step INTEGER NOT NULL,
        true_return REAL NOT NULL,
        true_rewards TEXT NOT NULL,
        next_observation TEXT,
        terminated INTEGER,
        truncated INTEGER,
        PRIMARY KEY (query_id, item, side)
    )""",
    """CREATE TABLE IF NOT EXISTS answerer_status (
        answerer TEXT NOT NULL,
        seen_at REAL NOT NULL,
        env_id TEXT NOT NULL,
        feedback_types TEXT NOT NULL,
        started_at REAL NOT NULL,
        details TEXT NOT NULL,
        PRIMARY KEY (answerer, seen_at)
    )""",
)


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
    answered_at: float
    """Unix time (s) the answer was stored (for shared feedback: when the answerer sent it)."""
    latency_s: float | None
    """Seconds from sending the query to its answer (shared feedback: the answerer's own time)."""


@dataclass(frozen=True)
class LoggedQuery:
    """One row of the query log, without the message bytes (``status`` tells which fields are set)."""

    query_id: str
    feedback_type: FeedbackType
    items: int
    origin: Origin
    status: QueryStatus
    attempts: int
    created_at: float
    answered_at: float | None
    answerer: str | None
    latency_s: float | None
    error: str | None


@dataclass(frozen=True)
class Recording:
    """What the learner recorded of a segment it asked about, beside the segment it sent.

    Attributes:
        episode_step: the step within its episode where it starts.
        true_rewards: ``(T,)`` float64, the environment's reward of each step.
        next_observation: ``obs_shape`` float64, the observation after its last action (None: not
            recorded).
        terminated: whether its last step ended the episode in a terminal state (None: not recorded).
        truncated: whether its last step hit the episode's time limit (None: not recorded).
    """

    episode_step: int
    true_rewards: np.ndarray
    next_observation: np.ndarray | None
    terminated: bool | None
    truncated: bool | None


RecordingKey = tuple[str, int, int]
"""(query id, item, side): side 1 is the second segment of a pair, else 0."""


@dataclass(frozen=True)
class SeenStatus:
    """An answerer's status, and when the learner read it (Unix time, s)."""

    seen_at: float
    status: AnswererStatus


class FeedbackStore:
    """The run's query log. Thread-safe: one connection, serialised by a lock.

    Args:
        path: the SQLite file (created with its tables if missing, brought to ``LAYOUT_VERSION``
            if older).

    Raises:
        ValueError: the file has a newer layout than this code knows.
    """

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._lock = threading.Lock()
        try:
            self._upgrade()
        except BaseException:
            self._db.close()
            raise

    def _upgrade(self) -> None:
        with self._lock, self._transaction():  # one transaction: two processes opening it migrate once
            version = int(self._db.execute("PRAGMA user_version").fetchone()[0])
            if version > LAYOUT_VERSION:
                raise ValueError(
                    f"{self.path} has layout {version}; this learner knows layouts up to {LAYOUT_VERSION}: update it"
                )
            for statement in _LAYOUT:
                self._db.execute(statement)
            if version < 1:
                self._fill_labels()
            if version < LAYOUT_VERSION:
                self._db.execute(f"PRAGMA user_version = {LAYOUT_VERSION}")

    def _fill_labels(self) -> None:
        """Labels of the answers an older layout holds only as reply bytes."""
        rows = self._db.execute("SELECT reply FROM queries WHERE status = ?", (QueryStatus.ANSWERED,)).fetchall()
        for (reply,) in rows:
            self._insert_labels(_decode_reply(reply))

    @contextmanager
    def _transaction(self) -> Iterator[None]:
        """BEGIN ... COMMIT (ROLLBACK on an exception); the caller holds the lock."""
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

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

    def add_recordings(self, query: Query, items: Sequence[tuple[RecordedSegment, ...]]) -> None:
        """Keep what the learner recorded of the segments ``query`` asks about (``items`` as
        ``build_query`` took them): their true rewards and the observation after each, never sent.
        A demonstration query asks about start states only: nothing is kept."""
        if KINDS[query.feedback_type].asked is Asked.START:
            return
        rows = [
            (query.query_id, item, side, *_recording_row(recorded))
            for item, segments in enumerate(items)
            for side, recorded in enumerate(segments)
        ]
        with self._lock, self._transaction():
            self._db.executemany(
                "INSERT OR IGNORE INTO recordings (query_id, item, side, episode_step, true_return, true_rewards,"
                " next_observation, terminated, truncated) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )

    def add_answerer_status(self, status: AnswererStatus, seen_at: float | None = None) -> None:
        """Keep an answerer's status as read now (or at ``seen_at``): its teacher settings, rating
        bins and counts, as the answerer reports them."""
        with self._lock:
            self._db.execute(
                "INSERT OR REPLACE INTO answerer_status (answerer, seen_at, env_id, feedback_types, started_at,"
                " details) VALUES (?, ?, ?, ?, ?, ?)",
                (
                    status.answerer,
                    time.time() if seen_at is None else seen_at,
                    status.env_id,
                    json.dumps([t.value for t in status.feedback_types]),
                    status.started_at,
                    json.dumps(status.details, default=_json_plain),
                ),
            )

    def attempted(self, query_id: str, error: str | None = None) -> None:
        with self._lock:
            self._db.execute(
                "UPDATE queries SET attempts = attempts + 1, error = ? WHERE query_id = ?", (error, query_id)
            )

    def answered(self, reply: Reply, latency_s: float) -> bool:
        """Record the answer to a pending query; False if it had one already (a duplicate)."""
        with self._lock, self._transaction():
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
            if cursor.rowcount == 1:
                self._insert_labels(reply)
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
        with self._lock, self._transaction():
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
            if cursor.rowcount == 1:
                self._insert_labels(record.reply)
            return cursor.rowcount == 1

    def _insert_labels(self, reply: Reply) -> None:
        """The caller holds the lock, inside the transaction that stores the reply."""
        self._db.executemany(
            "INSERT OR REPLACE INTO labels (query_id, item, feedback_type, skipped, rating, preference, found, steps,"
            " reward, second_reward) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                (
                    reply.query_id,
                    label.item,
                    reply.feedback_type.value,
                    label.skipped,
                    label.rating,
                    label.preference,
                    label.found,
                    label.steps,
                    label.reward,
                    label.second_reward,
                )
                for label in item_labels(reply)
            ],
        )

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
                "SELECT query, reply, origin, answered_at, latency_s FROM queries WHERE status = ?"
                " ORDER BY answered_at, rowid",
                (QueryStatus.ANSWERED,),
            ).fetchall()
        for query, reply, origin, answered_at, latency_s in rows:
            yield Answered(_decode_query(query), _decode_reply(reply), Origin(origin), float(answered_at),
                           None if latency_s is None else float(latency_s))  # fmt: skip

    def query_log(self) -> list[LoggedQuery]:
        """Every logged query (any status, any origin), oldest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT query_id, feedback_type, items, origin, status, attempts, created_at, answered_at, answerer,"
                " latency_s, error FROM queries ORDER BY created_at, rowid"
            ).fetchall()
        return [_logged(*row) for row in rows]

    def recordings(self) -> dict[RecordingKey, Recording]:
        """What ``add_recordings`` kept, by (query id, item, side)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT query_id, item, side, episode_step, true_rewards, next_observation, terminated, truncated"
                " FROM recordings"
            ).fetchall()
        return {
            (query_id, int(item), int(side)): Recording(
                int(step),
                np.asarray(json.loads(rewards), dtype=np.float64),
                None if next_obs is None else np.asarray(json.loads(next_obs), dtype=np.float64),
                None if terminated is None else bool(terminated),
                None if truncated is None else bool(truncated),
            )
            for query_id, item, side, step, rewards, next_obs, terminated, truncated in rows
        }

    def has_termination(self) -> bool:
        """Whether a kept recording ended its episode by termination (a resumed run has seen the agent fall)."""
        with self._lock:
            return self._db.execute("SELECT 1 FROM recordings WHERE terminated = 1 LIMIT 1").fetchone() is not None

    def answerer_statuses(self) -> list[SeenStatus]:
        """Every status ``add_answerer_status`` kept, in the order they were read."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seen_at, answerer, env_id, feedback_types, started_at, details FROM answerer_status"
                " ORDER BY seen_at, answerer"
            ).fetchall()
        return [_seen(*row) for row in rows]

    def counts(self) -> dict[tuple[FeedbackType, QueryStatus], int]:
        """Items per (type, status) of this run's own queries."""
        with self._lock:
            rows = self._db.execute(
                "SELECT feedback_type, status, SUM(items) FROM queries WHERE origin = ? GROUP BY feedback_type, status",
                (Origin.OWN,),
            ).fetchall()
        return {(FeedbackType(t), QueryStatus(s)): int(n) for t, s, n in rows}


def item_count(query: Query) -> int:
    """Items in a query (segments, pairs or start states)."""
    return len(asked_items(query))


def _recording_row(recorded: RecordedSegment) -> tuple[object, ...]:
    rewards = np.asarray(recorded.true_rewards, dtype=np.float64)
    next_obs = None if recorded.next_observation is None else json.dumps(recorded.next_observation.tolist())
    return (recorded.episode_step, float(rewards.sum()), json.dumps(rewards.tolist()), next_obs,
            recorded.terminated, recorded.truncated)  # fmt: skip


def _logged(
    query_id: str, feedback_type: str, items: int, origin: str, status: str, attempts: int, created_at: float,
    answered_at: float | None, answerer: str | None, latency_s: float | None, error: str | None,
) -> LoggedQuery:  # fmt: skip
    return LoggedQuery(query_id, FeedbackType(feedback_type), int(items), Origin(origin), QueryStatus(status),
                       int(attempts), float(created_at), answered_at, answerer, latency_s, error)  # fmt: skip


def _seen(seen_at: float, answerer: str, env_id: str, types: str, started_at: float, details: str) -> SeenStatus:
    feedback_types = tuple(FeedbackType(t) for t in json.loads(types))
    return SeenStatus(float(seen_at), AnswererStatus(answerer, env_id, feedback_types, float(started_at),
                                                     json.loads(details)))  # fmt: skip


def _json_plain(value: object) -> object:
    """numpy scalars and arrays (status details may hold them) as what JSON writes."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _decode_query(data: bytes) -> Query:
    message = decode(data)
    return message  # type: ignore[return-value]


def _decode_reply(data: bytes) -> Reply:
    message = decode(data)
    return message  # type: ignore[return-value]
