"""The run's query log: states of a query, shared feedback, resuming, and the exported dataset."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from learner_client.feedback.records import FeedbackStore, Origin, QueryStatus, item_count, read_export
from protocol import (
    Backend,
    ComparisonQuery,
    ComparisonReply,
    CorrectionQuery,
    DemonstrationQuery,
    DescriptionQuery,
    DescriptivePreferenceQuery,
    FeedbackRecord,
    FeedbackType,
    Message,
    Preference,
    Query,
    RatingQuery,
    RatingReply,
    Segment,
    SimState,
    decode,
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


def test_export_writes_protocol_feedback_records(store: FeedbackStore, tmp_path: Path) -> None:
    own = _rating_query("own")
    store.add_query(own, items=2)
    store.add_query(_rating_query("unanswered"), items=2)
    own_reply = RatingReply("own", "oracle-1", ratings=(2, None))
    store.answered(own_reply, latency_s=0.125)
    shared_query = _comparison_query("shared", n=1)
    shared_reply = ComparisonReply("shared", "oracle-2", preferences=(Preference.EQUAL,))
    # answered_at later than now: exports follow arrival order, the shared one second
    store.add_shared(FeedbackRecord(ENV, shared_query, shared_reply, answered_at=4_000_000_000.0, latency_s=0.5))

    path = tmp_path / "dataset.msgpack"
    assert store.export(path) == 2
    records = list(read_export(path))
    assert [type(r) for r in records] == [FeedbackRecord, FeedbackRecord]
    first, second = records
    assert first.env_id == ENV and _same(first.query, own) and _same(first.reply, own_reply)
    assert first.latency_s == 0.125 and first.answered_at > 1e9
    assert _same(second.query, shared_query) and _same(second.reply, shared_reply)
    assert second.answered_at == 4_000_000_000.0 and second.latency_s == 0.5
    # Each record is one protocol message: the file is exactly their encodings, back to back.
    assert path.read_bytes() == encode(first) + encode(second)
    assert all(_same(decode(encode(r)), r) for r in records)


def test_an_empty_export_and_a_file_of_other_messages(store: FeedbackStore, tmp_path: Path) -> None:
    empty = tmp_path / "empty.msgpack"
    assert store.export(empty) == 0 and list(read_export(empty)) == []
    queries = tmp_path / "queries.msgpack"
    queries.write_bytes(encode(_rating_query("q")))
    with pytest.raises(ValueError, match="RatingQuery, not feedback records"):
        list(read_export(queries))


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
