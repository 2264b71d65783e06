"""Valid queries to an ``oracle-server`` process over Zenoh: replies, records, status, liveliness."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

import protocol as p
from network.asker import FeedbackClient
from oracle_server.ask import one_query_per_type
from protocol import FeedbackType
from protocol.codec import REPLY_CLASSES
from simulation.simulators import make_simulator, replay
from tests.support import TEST_ENV
from tests.support.servers import MAIN_ANSWERER

REPLY_TYPES: dict[FeedbackType, type] = {cls.feedback_type: cls for cls in REPLY_CLASSES}
ITEMS_FIELD = {
    FeedbackType.RATING: "ratings",
    FeedbackType.COMPARISON: "preferences",
    FeedbackType.DEMONSTRATION: "demonstrations",
    FeedbackType.CORRECTION: "corrections",
    FeedbackType.DESCRIPTION: "descriptions",
    FeedbackType.DESCRIPTIVE_PREFERENCE: "preferences",
}
EXPECTED_ITEMS = {
    FeedbackType.RATING: 2,
    FeedbackType.COMPARISON: 1,
    FeedbackType.DEMONSTRATION: 1,
    FeedbackType.CORRECTION: 1,
    FeedbackType.DESCRIPTION: 1,
    FeedbackType.DESCRIPTIVE_PREFERENCE: 1,
}
"""Items of each query of ``one_query_per_type``: the reply must have as many."""


def _assert_replays(segment: p.Segment) -> None:
    """The asker can replay a segment the oracle gave back (spec § 6), in its own simulator."""
    sim = make_simulator(TEST_ENV)
    try:
        rewards = replay(sim, segment, rtol=1e-5, atol=1e-5)
    finally:
        sim.close()
    assert rewards.shape == (len(segment),)


def _check_description(description: p.Description, segment: p.Segment) -> None:
    assert description.assignments.shape == (len(segment),)
    ids = [c.cluster_id for c in description.clusters]
    assert ids == sorted(set(ids)) == sorted(set(description.assignments.tolist()))
    assert all(0 <= i < 50 for i in ids)  # the server runs --clusters 50
    for cluster in description.clusters:
        assert cluster.mean_observation.shape == segment.observations.shape[1:]
        assert cluster.mean_action.shape == segment.actions.shape[1:]
        assert cluster.size >= 1


def _check_items(query: p.Query, reply: p.Reply) -> None:
    """Item by item, the reply answers the query (types, lengths, start states)."""
    items = getattr(reply, ITEMS_FIELD[query.feedback_type])
    assert len(items) == EXPECTED_ITEMS[query.feedback_type]
    if isinstance(query, p.RatingQuery):
        assert all(r is None or (isinstance(r, int) and 1 <= r <= 10) for r in items)
    elif isinstance(query, p.ComparisonQuery):
        assert all(r is None or isinstance(r, p.Preference) for r in items)
    elif isinstance(query, p.DemonstrationQuery):
        for start, demonstration in zip(query.starts, items, strict=True):
            assert demonstration is not None
            np.testing.assert_array_equal(demonstration.start.physics, start.physics)
            assert demonstration.start.elapsed_steps == start.elapsed_steps
            assert 1 <= len(demonstration) <= query.horizon
            _assert_replays(demonstration)
    elif isinstance(query, p.CorrectionQuery):
        for segment, correction in zip(query.segments, items, strict=True):
            assert isinstance(correction, p.Correction)
            if correction.segment is not None:
                np.testing.assert_array_equal(correction.segment.start.physics, segment.start.physics)
                assert 1 <= len(correction.segment) <= len(segment)
                _assert_replays(correction.segment)
    elif isinstance(query, p.DescriptionQuery):
        for segment, description in zip(query.segments, items, strict=True):
            if description is not None:
                _check_description(description, segment)
    elif isinstance(query, p.DescriptivePreferenceQuery):
        for (first, second), item in zip(query.pairs, items, strict=True):
            if item is not None:
                assert isinstance(item.preference, p.Preference)
                _check_description(item.first, first)
                _check_description(item.second, second)


def _wait_for(condition: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


@pytest.mark.parametrize("feedback_type", list(FeedbackType), ids=lambda t: t.value)
def test_every_type_gets_its_reply_over_zenoh(
    client: FeedbackClient, segments: list[p.Segment], feedback_type: FeedbackType
) -> None:
    queries = {q.feedback_type: q for q in one_query_per_type(TEST_ENV, segments, "six")}
    query = queries[feedback_type]
    reply = client.ask(query, MAIN_ANSWERER, timeout=30)
    assert isinstance(reply, REPLY_TYPES[feedback_type]), reply
    assert reply.query_id == query.query_id
    assert reply.answerer == MAIN_ANSWERER
    _check_items(query, reply)


def test_the_client_finds_the_server_and_picks_it(client: FeedbackClient) -> None:
    found = client.answerers()
    assert list(found) == [MAIN_ANSWERER]
    status = found[MAIN_ANSWERER]
    assert status.env_id == TEST_ENV
    assert set(status.feedback_types) == set(FeedbackType)
    assert client.pick(FeedbackType.DESCRIPTION) == MAIN_ANSWERER


def test_the_liveliness_token_is_visible_while_the_server_runs(session: zenoh.Session) -> None:
    keys = p.Keys()
    tokens = [str(r.ok.key_expr) for r in session.liveliness().get(keys.all_alive(TEST_ENV), timeout=2) if r.ok]
    assert tokens == [keys.alive(TEST_ENV, MAIN_ANSWERER)]
    seen: list[tuple[zenoh.SampleKind, str]] = []
    subscriber = session.liveliness().declare_subscriber(
        keys.all_alive(TEST_ENV), lambda sample: seen.append((sample.kind, str(sample.key_expr))), history=True
    )
    try:
        assert _wait_for(lambda: bool(seen), timeout=5)
        assert seen[0] == (zenoh.SampleKind.PUT, keys.alive(TEST_ENV, MAIN_ANSWERER))
    finally:
        subscriber.undeclare()


def test_every_answered_query_is_published_as_a_feedback_record(
    session: zenoh.Session, client: FeedbackClient, segments: list[p.Segment]
) -> None:
    records: list[p.FeedbackRecord] = []
    keys_seen: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        record = p.decode(sample.payload.to_bytes())
        with lock:
            keys_seen.append(str(sample.key_expr))
            records.append(record)  # type: ignore[arg-type]

    def ids() -> set[str]:
        with lock:
            return {r.query.query_id for r in records}

    subscriber = session.declare_subscriber(p.Keys().all_feedback(), on_sample)
    try:
        # A subscription needs a moment to reach the publisher: ask until a record comes back.
        for i in range(100):
            client.ask(p.RatingQuery(f"prime-{i}", TEST_ENV, segments=(segments[0],)), MAIN_ANSWERER)
            if _wait_for(lambda i=i: f"prime-{i}" in ids(), timeout=0.2):
                break
        else:
            pytest.fail("no feedback record arrived for 100 answered queries")
        started = time.time()
        queries = one_query_per_type(TEST_ENV, segments, "rec")
        replies = {q.query_id: client.ask(q, MAIN_ANSWERER) for q in queries}
        # An error reply is not published.
        wrong = p.RatingQuery("rec-wrong-env", "Walker2d-v5", segments=(segments[0],))
        assert isinstance(client.ask(wrong, MAIN_ANSWERER), p.ErrorReply)
        after = client.ask(p.RatingQuery("rec-after", TEST_ENV, segments=(segments[1],)), MAIN_ANSWERER)
        assert isinstance(after, p.RatingReply)
        wanted = {*replies, "rec-after"}
        assert _wait_for(lambda: wanted <= ids(), timeout=10), f"missing records: {wanted - ids()}"
        time.sleep(0.3)  # a record of the refused query would have arrived by now
        finished = time.time()
    finally:
        subscriber.undeclare()

    by_id = {r.query.query_id: (r, key) for r, key in zip(records, keys_seen, strict=True)}
    assert "rec-wrong-env" not in by_id
    assert len([r for r in records if r.query.query_id.startswith("rec-")]) == len(wanted), "duplicate records"
    for query in queries:
        record, key = by_id[query.query_id]
        assert key == p.Keys().feedback(query.feedback_type)
        assert record.env_id == TEST_ENV
        assert p.encode(record.query) == p.encode(query)
        assert p.encode(record.reply) == p.encode(replies[query.query_id])  # type: ignore[arg-type]
        assert started <= record.answered_at <= finished
        assert 0 <= record.latency_s <= finished - started


def test_a_reply_says_where_the_servers_time_went(session: zenoh.Session, segments: list[p.Segment]) -> None:
    query = p.RatingQuery("timed", TEST_ENV, (segments[0],))
    started = time.perf_counter()
    replies = list(session.get(p.Keys().query(TEST_ENV, FeedbackType.RATING, MAIN_ANSWERER), payload=p.encode(query)))
    round_trip = time.perf_counter() - started
    sample = replies[0].ok
    assert sample is not None and sample.attachment is not None
    pairs = dict(item.split("=") for item in sample.attachment.to_bytes().decode().split(";"))
    timings = {name: float(value) for name, value in pairs.items()}
    assert set(timings) == {"answer_s", "queued_s", "decode_s", "encode_s"}
    assert all(seconds >= 0 for seconds in timings.values())
    assert sum(timings.values()) < round_trip


def test_no_record_is_built_while_nobody_subscribes_to_the_feedback_topics(
    session: zenoh.Session, client: FeedbackClient, segments: list[p.Segment]
) -> None:
    def counts() -> tuple[int, int]:
        status = client.status(MAIN_ANSWERER)
        assert status is not None
        return int(status.details["records_published"]), int(status.details["records_unheard"])  # type: ignore[call-overload]

    published, unheard = counts()
    for i in range(3):
        reply = client.ask(p.RatingQuery(f"unheard-{i}", TEST_ENV, (segments[0],)), MAIN_ANSWERER)
        assert isinstance(reply, p.RatingReply)
    assert _wait_for(lambda: counts() == (published, unheard + 3), timeout=5), counts()

    heard: list[str] = []
    subscriber = session.declare_subscriber(
        p.Keys().feedback(FeedbackType.RATING),
        lambda s: heard.append(p.decode(s.payload.to_bytes()).query.query_id),  # type: ignore[union-attr]
    )
    try:
        for i in range(100):  # until the subscription has reached the server
            client.ask(p.RatingQuery(f"heard-{i}", TEST_ENV, (segments[0],)), MAIN_ANSWERER)
            if _wait_for(lambda i=i: f"heard-{i}" in heard, timeout=0.2):
                break
        else:
            pytest.fail("no record arrived for 100 answered queries")
        now_published, _ = counts()
        assert now_published >= published + 1
    finally:
        subscriber.undeclare()


def test_status_reports_calibration_clusters_experts_counts_and_latencies(
    client: FeedbackClient, segments: list[p.Segment]
) -> None:
    before = client.status(MAIN_ANSWERER)
    assert before is not None
    for query in one_query_per_type(TEST_ENV, segments, "status"):
        assert not isinstance(client.ask(query, MAIN_ANSWERER), p.ErrorReply)
    refused = client.ask(p.RatingQuery("status-bad", "Walker2d-v5", segments=(segments[0],)), MAIN_ANSWERER)
    assert isinstance(refused, p.ErrorReply)

    def counted(status: p.AnswererStatus) -> int:
        replies, errors = status.details["replies"], status.details["errors"]
        assert isinstance(replies, dict) and isinstance(errors, dict)
        return sum(replies.values()) + sum(errors.values())

    # The counts are updated just after each reply goes out: wait for the last one.
    deadline = time.monotonic() + 5
    while True:
        status = client.status(MAIN_ANSWERER)
        assert status is not None
        if counted(status) >= counted(before) + 7 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert status.answerer == MAIN_ANSWERER
    assert status.env_id == TEST_ENV
    assert set(status.feedback_types) == set(FeedbackType)
    assert before.started_at == status.started_at <= time.time()

    details = status.details
    # 2 experts + 4 checkpoints + random behaviour, 20 segments and 500 steps from each.
    assert details["calibration_sources"] == 7
    assert details["calibration_segments"] == 7 * 20
    assert details["calibration_steps"] == 7 * 500
    assert details["clusters"] == 50
    assert sorted(details["experts"]) == ["ppo_seed0", "ppo_seed1"]  # type: ignore[call-overload]
    assert details["workers"] == 2
    assert isinstance(details["pending"], int)

    replies, errors, latency = details["replies"], details["errors"], details["latency"]
    assert isinstance(replies, dict) and isinstance(errors, dict) and isinstance(latency, dict)
    before_replies = before.details["replies"]
    before_errors = before.details["errors"]
    assert isinstance(before_replies, dict) and isinstance(before_errors, dict)
    for feedback_type in FeedbackType:
        t = feedback_type.value
        assert replies[t] == before_replies.get(t, 0) + 1, t
        assert 0 < latency[t]["p50_ms"] <= latency[t]["p99_ms"] < 30_000, t
    assert errors["wrong_environment"] == before_errors.get("wrong_environment", 0) + 1
    assert counted(status) == counted(before) + 7
    answered = details["answered"]
    assert isinstance(answered, dict)
    assert all(answered[t.value] >= 1 for t in FeedbackType)


def test_four_threads_asking_at_once_all_get_their_own_replies(
    client: FeedbackClient, segments: list[p.Segment]
) -> None:
    results: dict[str, p.Reply | p.ErrorReply | BaseException] = {}
    asked: dict[str, int] = {}
    lock = threading.Lock()
    barrier = threading.Barrier(4)

    def ask_some(thread: int) -> None:
        barrier.wait()
        for i in range(5):
            query_id = f"conc-{thread}-{i}"
            chosen = tuple(segments[(thread + i + k) % len(segments)] for k in range(1 + (thread + i) % 3))
            try:
                reply: p.Reply | p.ErrorReply | BaseException = client.ask(
                    p.RatingQuery(query_id, TEST_ENV, segments=chosen), MAIN_ANSWERER, timeout=60
                )
            except BaseException as error:  # reported below, with the others
                reply = error
            with lock:
                results[query_id] = reply
                asked[query_id] = len(chosen)

    threads = [threading.Thread(target=ask_some, args=(t,)) for t in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert not any(t.is_alive() for t in threads)
    for thread in range(4):
        for i in range(5):
            query_id = f"conc-{thread}-{i}"
            reply = results[query_id]
            assert isinstance(reply, p.RatingReply), f"{query_id}: {reply!r}"
            assert reply.query_id == query_id
            assert len(reply.ratings) == asked[query_id]
            assert all(r is not None and 1 <= r <= 10 for r in reply.ratings)


def test_a_query_over_the_message_limit_fails_in_the_client_before_sending(
    client: FeedbackClient, segments: list[p.Segment]
) -> None:
    # 1000 steps of 3999 float64 features: 32 MB, a valid segment but over MAX_MESSAGE_BYTES.
    huge = p.Segment(
        observations=np.zeros((1000, 3999)),
        actions=np.zeros((1000, 3)),
        start=segments[0].start,
    )
    with pytest.raises(p.ProtocolError, match="exceeds the limit"):
        client.ask(p.RatingQuery("too-big", TEST_ENV, segments=(huge,)), MAIN_ANSWERER)

    def nothing_pending() -> bool:
        status = client.status(MAIN_ANSWERER)
        return status is not None and status.details["pending"] == 0

    assert _wait_for(nothing_pending, timeout=5)
