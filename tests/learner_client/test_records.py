"""The run's query log: states of a query, shared feedback, resuming, labels as columns, the
migration of a database in the old layout, and what the learner records beside its queries."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from learner_client.feedback.records import LAYOUT_VERSION, FeedbackStore, Origin, QueryStatus, item_count
from learner_client.segments import RecordedSegment
from protocol import (
    AnswererStatus,
    Backend,
    ClusterDescription,
    ComparisonQuery,
    ComparisonReply,
    Correction,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    Description,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreference,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    FeedbackRecord,
    FeedbackType,
    Message,
    Preference,
    Query,
    RatingQuery,
    RatingReply,
    Reply,
    Segment,
    SimState,
    encode,
)

ENV = "Hopper-v5"


def _segment(seed: int, length: int = 4) -> Segment:
    rng = np.random.default_rng(seed)
    start = SimState(Backend.MUJOCO, elapsed_steps=seed, physics=rng.normal(size=6))
    return Segment(rng.normal(size=(length, 3)), rng.uniform(-1, 1, size=(length, 2)), start)


def _rating_query(query_id: str, n: int = 2) -> RatingQuery:
    return RatingQuery(query_id, ENV, segments=tuple(_segment(i) for i in range(n)))


def _comparison_query(query_id: str, n: int = 3) -> ComparisonQuery:
    return ComparisonQuery(query_id, ENV, pairs=tuple((_segment(2 * i), _segment(2 * i + 1)) for i in range(n)))


def _same(a: Message, b: Message) -> bool:
    """Messages hold arrays (no ``==``): equal when their wire bytes are."""
    return encode(a) == encode(b)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[FeedbackStore]:
    opened = FeedbackStore(tmp_path / "run" / "feedback.sqlite")  # its directory is created
    yield opened
    opened.close()


def test_a_query_is_pending_until_its_first_answer(store: FeedbackStore) -> None:
    query = _rating_query("q1")
    assert store.status_of("q1") is None and store.attempts("q1") == 0
    store.add_query(query, items=2)
    assert store.status_of("q1") is QueryStatus.PENDING
    assert [_same(q, query) for q in store.pending()] == [True]
    assert list(store.answers()) == []

    store.attempted("q1", "TimeoutError: no reply")
    store.attempted("q1")
    assert store.attempts("q1") == 2

    first = RatingReply("q1", "oracle-a", ratings=(3, None))
    assert store.answered(first, latency_s=0.25)
    assert store.status_of("q1") is QueryStatus.ANSWERED
    assert store.pending() == []
    # A duplicate (the direct reply and the same answer on feedback/*, or another answerer) is ignored.
    assert not store.answered(RatingReply("q1", "oracle-b", ratings=(9, 9)), latency_s=0.1)
    (answered,) = store.answers()
    assert answered.origin is Origin.OWN and _same(answered.query, query) and _same(answered.reply, first)


def test_adding_a_query_again_keeps_the_first(store: FeedbackStore) -> None:
    store.add_query(_rating_query("q1", n=2), items=2)
    store.add_query(_rating_query("q1", n=3), items=3)  # a re-sent pending query is logged again: no-op
    assert len(store.pending()) == 1 and len(store.pending()[0].segments) == 2  # type: ignore[union-attr]
    assert store.counts() == {(FeedbackType.RATING, QueryStatus.PENDING): 2}


def test_only_a_pending_query_fails(store: FeedbackStore) -> None:
    store.add_query(_rating_query("q1"), items=2)
    store.add_query(_rating_query("q2"), items=2)
    store.failed("q1", "bad_request: no")
    assert store.status_of("q1") is QueryStatus.FAILED
    assert [q.query_id for q in store.pending()] == ["q2"]
    assert store.answered(RatingReply("q2", "oracle", ratings=(1, 2)), latency_s=0.1)
    store.failed("q2", "TimeoutError")  # too late: it has its answer
    assert store.status_of("q2") is QueryStatus.ANSWERED
    store.failed("unknown", "whatever")  # no such query: nothing happens
    assert store.status_of("unknown") is None


def test_pending_oldest_first_and_answers_in_arrival_order(store: FeedbackStore) -> None:
    for i in range(5):
        store.add_query(_rating_query(f"q{i}"), items=2)
    assert [q.query_id for q in store.pending()] == ["q0", "q1", "q2", "q3", "q4"]
    for i in (3, 0, 4):
        assert store.answered(RatingReply(f"q{i}", "oracle", ratings=(i + 1, i + 1)), latency_s=0.1)
    assert [a.query.query_id for a in store.answers()] == ["q3", "q0", "q4"]
    assert [q.query_id for q in store.pending()] == ["q1", "q2"]


def test_counts_are_items_per_type_and_status_of_own_queries(store: FeedbackStore) -> None:
    store.add_query(_rating_query("r1", n=2), items=2)
    store.add_query(_rating_query("r2", n=4), items=4)
    store.add_query(_rating_query("r3", n=1), items=1)
    store.add_query(_comparison_query("c1", n=3), items=3)
    store.answered(RatingReply("r1", "oracle", ratings=(1, 2)), latency_s=0.1)
    store.failed("r3", "bad_request")
    shared = _comparison_query("other", n=2)
    store.add_shared(FeedbackRecord(ENV, shared, ComparisonReply("other", "o", (Preference.FIRST, None)), 1.0, 0.1))
    assert store.counts() == {
        (FeedbackType.RATING, QueryStatus.ANSWERED): 2,
        (FeedbackType.RATING, QueryStatus.PENDING): 4,
        (FeedbackType.RATING, QueryStatus.FAILED): 1,
        (FeedbackType.COMPARISON, QueryStatus.PENDING): 3,
    }


def test_shared_feedback_is_stored_once_and_never_resent(store: FeedbackStore) -> None:
    query = _comparison_query("theirs", n=2)
    reply = ComparisonReply("theirs", "oracle", preferences=(Preference.SECOND, Preference.EQUAL))
    record = FeedbackRecord(ENV, query, reply, answered_at=1_700_000_000.5, latency_s=0.02)
    assert store.add_shared(record)
    assert not store.add_shared(record)  # seen again (several subscribers, a re-publication)
    assert store.status_of("theirs") is QueryStatus.ANSWERED
    assert store.pending() == [] and store.counts() == {}
    (answered,) = store.answers()
    assert answered.origin is Origin.SHARED and _same(answered.query, query) and _same(answered.reply, reply)

    # Our own query, published back on feedback/* by the oracle, is not taken for another learner's.
    own = _rating_query("mine")
    store.add_query(own, items=2)
    own_record = FeedbackRecord(ENV, own, RatingReply("mine", "oracle", ratings=(4, 5)), 1_700_000_001.0, 0.1)
    assert not store.add_shared(own_record)
    assert store.status_of("mine") is QueryStatus.PENDING and [q.query_id for q in store.pending()] == ["mine"]


def test_a_reopened_store_resumes_where_it_stopped(tmp_path: Path) -> None:
    path = tmp_path / "feedback.sqlite"
    store = FeedbackStore(path)
    answered_query, pending_query = _rating_query("a"), _comparison_query("p")
    store.add_query(answered_query, items=2)
    store.add_query(pending_query, items=3)
    store.add_query(_rating_query("f"), items=2)
    store.attempted("p", "TimeoutError")
    reply = RatingReply("a", "oracle", ratings=(7, 8))
    store.answered(reply, latency_s=0.3)
    store.failed("f", "unsupported_type")
    counts = store.counts()
    store.close()

    resumed = FeedbackStore(path)
    try:
        (pending,) = resumed.pending()
        assert _same(pending, pending_query)  # re-sent under the same id: the oracle answers it as before
        assert resumed.attempts("p") == 1
        (answer,) = resumed.answers()
        assert _same(answer.query, answered_query) and _same(answer.reply, reply)
        assert resumed.counts() == counts
        assert not resumed.answered(RatingReply("a", "oracle", ratings=(1, 1)), latency_s=0.1)  # still a duplicate
        assert resumed.answered(ComparisonReply("p", "oracle", (Preference.FIRST,) * 3), latency_s=0.1)
        assert resumed.pending() == []
    finally:
        resumed.close()


def test_concurrent_writers_lose_nothing(store: FeedbackStore) -> None:
    """The agent's planner, the dispatcher's workers and Zenoh's callback thread share one store."""

    def work(worker: int) -> None:
        for i in range(25):
            query_id = f"w{worker}-{i}"
            store.add_query(_rating_query(query_id, n=1), items=1)
            store.attempted(query_id)
            if i % 2 == 0:
                store.answered(RatingReply(query_id, "oracle", ratings=(5,)), latency_s=0.01)

    threads = [threading.Thread(target=work, args=(w,)) for w in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert store.counts() == {
        (FeedbackType.RATING, QueryStatus.ANSWERED): 52,
        (FeedbackType.RATING, QueryStatus.PENDING): 48,
    }
    assert all(store.attempts(f"w{w}-{i}") == 1 for w in range(4) for i in range(25))


def test_item_count_of_every_query_type() -> None:
    segments = tuple(_segment(i) for i in range(3))
    queries: list[Query] = [
        RatingQuery("a", ENV, segments=segments),
        ComparisonQuery("b", ENV, pairs=((segments[0], segments[1]),)),
        DemonstrationQuery("c", ENV, starts=tuple(s.start for s in segments[:2]), horizon=4),
        CorrectionQuery("d", ENV, segments=segments[:1]),
        DescriptionQuery("e", ENV, segments=segments),
        DescriptivePreferenceQuery("f", ENV, pairs=((segments[0], segments[1]), (segments[1], segments[2]))),
    ]
    assert [item_count(q) for q in queries] == [3, 1, 2, 1, 3, 2]


# --- labels as columns, the old layout, recordings and statuses ---------------------------------

_OLD_LAYOUT = """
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
"""The layout of every feedback.sqlite written before labels were columns (user_version 0)."""


def _description(reward: float) -> Description:
    clusters = (
        ClusterDescription(0, np.zeros(3), np.zeros(2), reward=reward, size=3),
        ClusterDescription(2, np.ones(3), np.ones(2), reward=-1.0, size=5),
    )
    return Description.from_clusters(np.array([0, 2, 2, 0]), clusters)


def _every_type() -> list[tuple[Query, Reply]]:
    """One answered query of each type, each with a skipped item (or a correction that found none)."""
    s = [_segment(i) for i in range(6)]
    first, second = _description(0.5), _description(2.0)
    return [
        (RatingQuery("r", ENV, segments=(s[0], s[1])), RatingReply("r", "o", ratings=(7, None))),
        (ComparisonQuery("c", ENV, pairs=((s[0], s[1]), (s[2], s[3]))),
         ComparisonReply("c", "o", preferences=(Preference.FIRST, None))),
        (DemonstrationQuery("d", ENV, starts=(s[0].start, s[1].start), horizon=4),
         DemonstrationReply("d", "o", demonstrations=(_segment(9, length=3), None))),
        (CorrectionQuery("k", ENV, segments=(s[0], s[1], s[2])),
         CorrectionReply("k", "o", corrections=(Correction(_segment(8)), Correction(None), None))),
        (DescriptionQuery("e", ENV, segments=(s[4], s[5])), DescriptionReply("e", "o", descriptions=(first, None))),
        (DescriptivePreferenceQuery("f", ENV, pairs=((s[4], s[5]),)),
         DescriptivePreferenceReply("f", "o", preferences=(DescriptivePreference(Preference.SECOND, first, second),))),
    ]  # fmt: skip


EXPECTED_LABELS = [  # query_id, item, type, skipped, rating, preference, found, steps, reward, second_reward
    ("c", 0, "comparison", 0, None, "first", None, None, None, None),
    ("c", 1, "comparison", 1, None, None, None, None, None, None),
    ("d", 0, "demonstration", 0, None, None, None, 3, None, None),
    ("d", 1, "demonstration", 1, None, None, None, None, None, None),
    ("e", 0, "description", 0, None, None, None, None, _description(0.5).reward, None),
    ("e", 1, "description", 1, None, None, None, None, None, None),
    ("f", 0, "descriptive_preference", 0, None, "second", None, None, _description(0.5).reward,
     _description(2.0).reward),
    ("k", 0, "correction", 0, None, None, 1, 4, None, None),
    ("k", 1, "correction", 0, None, None, 0, None, None, None),
    ("k", 2, "correction", 1, None, None, None, None, None, None),
    ("r", 0, "rating", 0, 7, None, None, None, None, None),
    ("r", 1, "rating", 1, None, None, None, None, None, None),
]  # fmt: skip


def _labels(path: Path) -> list[tuple[object, ...]]:
    """The labels table, read as any SQLite client reads it."""
    with sqlite3.connect(path) as db:
        return db.execute(
            "SELECT query_id, item, feedback_type, skipped, rating, preference, found, steps, reward, second_reward"
            " FROM labels ORDER BY query_id, item"
        ).fetchall()


def test_the_labels_of_every_type_are_columns(store: FeedbackStore) -> None:
    assert _description(0.5).reward == pytest.approx(-0.25)  # the region's mean over its pairs
    for query, reply in _every_type():
        store.add_query(query, item_count(query))
        assert store.answered(reply, latency_s=0.1)
    assert _labels(store.path) == EXPECTED_LABELS
    # a duplicate answer changes nothing, a shared query brings its labels
    assert not store.answered(RatingReply("r", "o", ratings=(1, 1)), latency_s=0.1)
    shared = FeedbackRecord(ENV, _rating_query("s", n=1), RatingReply("s", "other", ratings=(4,)), 1.0, 0.2)
    assert store.add_shared(shared)
    assert _labels(store.path) == sorted([*EXPECTED_LABELS, ("s", 0, "rating", 0, 4, None, None, None, None, None)])


def test_a_preference_between_sampled_clusters_is_labelled_with_their_rewards(store: FeedbackStore) -> None:
    first, second = _description(0.5), _description(2.0)  # cluster 0's reward 0.5 and 2.0; cluster 2's -1.0
    query = DescriptivePreferenceQuery("g", ENV, pairs=((_segment(0), _segment(1)),))
    judged = DescriptivePreference(Preference.FIRST, first, second, first_cluster=0, second_cluster=2)
    store.add_query(query, item_count(query))
    assert store.answered(DescriptivePreferenceReply("g", "o", preferences=(judged,)), latency_s=0.1)
    assert _labels(store.path) == [("g", 0, "descriptive_preference", 0, None, "first", None, None, 0.5, -1.0)]
    [answered] = store.answers()  # the reply's bytes (schema version 4) read back with the clusters named
    assert isinstance(answered.reply, DescriptivePreferenceReply) and answered.reply.preferences[0] is not None
    assert (answered.reply.preferences[0].first_cluster, answered.reply.preferences[0].second_cluster) == (0, 2)


def test_a_database_in_the_old_layout_is_migrated_and_stays_readable(tmp_path: Path) -> None:
    path = tmp_path / "feedback.sqlite"
    with sqlite3.connect(path) as db:  # written as every run before labels were columns wrote it
        db.executescript(_OLD_LAYOUT)
        for n, (query, reply) in enumerate(_every_type()):
            db.execute(
                "INSERT INTO queries (query_id, feedback_type, items, origin, status, attempts, created_at,"
                " answered_at, answerer, latency_s, query, reply) VALUES (?, ?, ?, 'own', 'answered', 1, ?, ?, ?, ?,"
                " ?, ?)",
                (query.query_id, query.feedback_type.value, item_count(query), 100.0 + n, 200.0 + n, reply.answerer,
                 0.5, encode(query), encode(reply)),
            )  # fmt: skip
        db.execute(
            "INSERT INTO queries (query_id, feedback_type, items, origin, status, created_at, query)"
            " VALUES ('p', 'rating', 2, 'own', 'pending', 300.0, ?)",
            (encode(_rating_query("p")),),
        )
        columns_before = db.execute("PRAGMA table_info(queries)").fetchall()
        assert db.execute("PRAGMA user_version").fetchone() == (0,)

    store = FeedbackStore(path)
    try:
        assert _labels(path) == EXPECTED_LABELS  # filled from the stored replies
        assert [a.query.query_id for a in store.answers()] == ["r", "c", "d", "k", "e", "f"]
        assert all(_same(a.reply, reply) for a, (_, reply) in zip(store.answers(), _every_type(), strict=True))
        assert [q.query_id for q in store.pending()] == ["p"]  # a resumed old run re-sends it
        assert store.answered(RatingReply("p", "o", ratings=(2, 3)), latency_s=0.1)
        assert ("p", 1, "rating", 0, 3, None, None, None, None, None) in _labels(path)
    finally:
        store.close()
    with sqlite3.connect(path) as db:
        assert db.execute("PRAGMA user_version").fetchone() == (LAYOUT_VERSION,)
        assert db.execute("PRAGMA table_info(queries)").fetchall() == columns_before  # older code reads it as before
    FeedbackStore(path).close()  # opening it again migrates nothing twice
    assert len(_labels(path)) == len(EXPECTED_LABELS) + 2


def test_a_database_of_a_newer_layout_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "feedback.sqlite"
    with sqlite3.connect(path) as db:
        db.execute(f"PRAGMA user_version = {LAYOUT_VERSION + 1}")
    with pytest.raises(ValueError, match=f"layout {LAYOUT_VERSION + 1}; this learner knows layouts up to"):
        FeedbackStore(path)


def _recorded(seed: int, ended: bool = False) -> RecordedSegment:
    segment = _segment(seed)
    rewards = np.arange(len(segment), dtype=np.float64) + seed
    return RecordedSegment(segment, rewards, episode_step=seed + 3, next_observation=np.full(3, seed / 7),
                           terminated=ended, truncated=False)  # fmt: skip


def test_recordings_are_kept_per_item_and_side(store: FeedbackStore) -> None:
    items = [(_recorded(1), _recorded(2, ended=True)), (_recorded(3), _recorded(4))]
    query = ComparisonQuery("c", ENV, pairs=tuple((a.segment, b.segment) for a, b in items))
    store.add_recordings(ComparisonQuery("c0", ENV, pairs=query.pairs[1:]), items[1:])
    assert not store.has_termination()  # a resumed run has seen its agent fall only if a recording says so
    store.add_recordings(query, items)
    assert store.has_termination()
    demonstration = DemonstrationQuery("d", ENV, starts=(items[0][0].segment.start,), horizon=4)
    store.add_recordings(demonstration, [(items[0][0],)])  # asks about a start state: nothing to keep
    kept = store.recordings()
    assert sorted(kept) == [("c", 0, 0), ("c", 0, 1), ("c", 1, 0), ("c", 1, 1), ("c0", 0, 0), ("c0", 0, 1)]
    for item, pair in enumerate(items):
        for side, recorded in enumerate(pair):
            recording = kept[("c", item, side)]
            assert recording.episode_step == recorded.episode_step
            np.testing.assert_array_equal(recording.true_rewards, recorded.true_rewards)
            np.testing.assert_array_equal(recording.next_observation, recorded.next_observation)  # type: ignore[arg-type]
            assert recording.terminated is recorded.terminated and recording.truncated is False
    with sqlite3.connect(store.path) as db:  # plain SQL reads them too
        row = db.execute(
            "SELECT true_return, json_extract(true_rewards, '$[1]'), json_array_length(next_observation), terminated"
            " FROM recordings WHERE query_id = 'c' AND item = 0 AND side = 1"
        ).fetchone()
    assert row == (float(items[0][1].true_rewards.sum()), 3.0, 3, 1)


def test_answerer_statuses_are_kept_as_read(store: FeedbackStore) -> None:
    details = {"beta": 0.1, "gamma": 0.99, "rating_edges": [1.0, 2.5], "answered": {"rating": 3},
               "workers": np.int64(2)}  # fmt: skip
    status = AnswererStatus("oracle-1", ENV, (FeedbackType.RATING, FeedbackType.COMPARISON), 1_700_000_000.0, details)
    store.add_answerer_status(status, seen_at=1_700_000_010.0)
    store.add_answerer_status(AnswererStatus("oracle-1", ENV, (FeedbackType.RATING,), 1.0), seen_at=1_700_000_070.0)
    first, second = store.answerer_statuses()
    assert first.seen_at == 1_700_000_010.0 and second.seen_at == 1_700_000_070.0
    assert first.status == AnswererStatus("oracle-1", ENV, status.feedback_types, 1_700_000_000.0,
                                          {**details, "workers": 2})  # fmt: skip
    with sqlite3.connect(store.path) as db:
        assert db.execute("SELECT json_extract(details, '$.beta') FROM answerer_status").fetchall() == [(0.1,), (None,)]


def test_the_query_log_lists_every_query_without_its_bytes(store: FeedbackStore) -> None:
    store.add_query(_rating_query("a"), items=2)
    store.add_query(_rating_query("b"), items=2)
    store.attempted("b", "TimeoutError")
    store.answered(RatingReply("a", "oracle", ratings=(1, 2)), latency_s=0.25)
    a, b = store.query_log()
    assert (a.query_id, a.status, a.answerer, a.latency_s, a.items) == ("a", QueryStatus.ANSWERED, "oracle", 0.25, 2)
    assert (b.query_id, b.status, b.attempts, b.error) == ("b", QueryStatus.PENDING, 1, "TimeoutError")
    assert b.answered_at is None and b.latency_s is None
    (answered,) = store.answers()
    assert answered.latency_s == 0.25 and answered.answered_at == a.answered_at
