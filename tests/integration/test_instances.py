"""Further ``oracle-server`` processes, each started for one test: shutdown and liveliness, overload,
and a server without experts."""

from __future__ import annotations

import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

import protocol as p
from network.asker import FeedbackClient, NoAnswererError
from network.zenoh_config import MSGPACK
from oracle_server.ask import one_query_per_type
from protocol import ErrorCode, FeedbackType
from tests.support import TEST_ENV
from tests.support.servers import open_session, running_server, start_server, stop_server, wait_ready

NO_EXPERTS = ("--workers", "1")
"""A server without ``--expert-dir`` and one worker: the cheapest to start."""


def _wait_for(condition: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _decode_all(replies: list[zenoh.Reply]) -> list[p.Message | str]:
    return [p.decode(r.ok.payload.to_bytes()) if r.ok is not None else f"zenoh error: {r.err}" for r in replies]


@pytest.mark.slow
def test_sigterm_finishes_the_query_in_flight_withdraws_the_token_and_exits_0(
    tmp_path: Path, segments: list[p.Segment]
) -> None:
    keys = p.Keys()
    aid = "it-liveliness"
    server = start_server(tmp_path, aid, expert_dir=None, args=NO_EXPERTS)
    try:
        wait_ready(server)
        with open_session(server) as session:
            events: list[tuple[zenoh.SampleKind, str]] = []
            subscriber = session.liveliness().declare_subscriber(
                keys.all_alive(TEST_ENV), lambda s: events.append((s.kind, str(s.key_expr))), history=True
            )
            try:
                client = FeedbackClient(session, TEST_ENV)
                assert _wait_for(lambda: bool(events), timeout=5)
                assert events == [(zenoh.SampleKind.PUT, keys.alive(TEST_ENV, aid))]
                assert list(client.answerers()) == [aid]

                # Two queries that take a while (256 segments to replay each, on one worker) are in
                # flight when SIGTERM comes: both must still be answered.
                slow = [p.RatingQuery(f"in-flight-{i}", TEST_ENV, segments=tuple(segments * 64)) for i in range(2)]
                key = keys.query(TEST_ENV, FeedbackType.RATING, aid)
                in_flight = [session.get(key, payload=p.encode(q), encoding=MSGPACK, timeout=60) for q in slow]

                def in_progress() -> bool:
                    status = client.status(aid, timeout=1)
                    return status is not None and status.details["pending"] >= 1  # type: ignore[operator]

                assert _wait_for(in_progress, timeout=10), "the slow queries never showed as pending"
                server.process.send_signal(signal.SIGTERM)
                for query, handle in zip(slow, in_flight, strict=True):
                    replies = _decode_all(list(handle))
                    assert len(replies) == 1, replies
                    reply = replies[0]
                    assert isinstance(reply, p.RatingReply), reply
                    assert reply.query_id == query.query_id and len(reply.ratings) == len(query.segments)

                assert _wait_for(lambda: len(events) >= 2, timeout=10), events
                assert events[1] == (zenoh.SampleKind.DELETE, keys.alive(TEST_ENV, aid))
                code = server.process.wait(20)
                assert code == 0, server.log()
                assert client.answerers(timeout=1) == {}
                with pytest.raises(NoAnswererError):
                    client.ask(p.RatingQuery("after-exit", TEST_ENV, segments=(segments[0],)), aid, timeout=2)
            finally:
                subscriber.undeclare()
    finally:
        code = stop_server(server)
    assert code == 0
    assert "stopped" in server.log()


def _burst(session: zenoh.Session, aid: str, segments: list[p.Segment]) -> dict[str, list[p.Message | str]]:
    """4 threads each fire 8 rating queries without waiting, then collect every reply of each."""
    key = p.Keys().query(TEST_ENV, FeedbackType.RATING, aid)
    results: dict[str, list[p.Message | str]] = {}
    lock = threading.Lock()
    barrier = threading.Barrier(4)

    def fire(thread: int) -> None:
        queries = [p.RatingQuery(f"burst-{thread}-{i}", TEST_ENV, segments=tuple(segments)) for i in range(8)]
        payloads = [p.encode(q) for q in queries]
        barrier.wait()
        handles = [session.get(key, payload=data, encoding=MSGPACK, timeout=60) for data in payloads]
        for query, handle in zip(queries, handles, strict=True):
            replies = _decode_all(list(handle))
            with lock:
                results[query.query_id] = replies

    threads = [threading.Thread(target=fire, args=(t,)) for t in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert not any(t.is_alive() for t in threads)
    return results


@pytest.fixture(scope="module")
def overloadable(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, zenoh.Session]]:
    """A server that takes one query at a time (``--max-pending 1 --workers 1``), and a session."""
    workdir = tmp_path_factory.mktemp("overload")
    with (
        running_server(workdir, "it-overload", expert_dir=None, args=("--max-pending", "1", *NO_EXPERTS)) as server,
        open_session(server) as session,
    ):
        yield server.answerer_id, session


@pytest.mark.slow
def test_overload_gets_overloaded_replies_loses_nothing_and_recovers(
    overloadable: tuple[str, zenoh.Session], segments: list[p.Segment]
) -> None:
    aid, session = overloadable
    client = FeedbackClient(session, TEST_ENV)
    before = client.status(aid)
    assert before is not None
    results = _burst(session, aid, segments)

    assert len(results) == 32
    lost_or_doubled = {qid: replies for qid, replies in results.items() if len(replies) != 1}
    assert not lost_or_doubled, "every get gets exactly one reply"
    outcomes = Counter(
        r[0].code.value if isinstance(r[0], p.ErrorReply) else type(r[0]).__name__ for r in results.values()
    )
    assert set(outcomes) <= {"overloaded", "RatingReply"}, outcomes
    assert outcomes["overloaded"] >= 1, outcomes
    assert outcomes["RatingReply"] >= 1, outcomes
    for query_id, (reply,) in results.items():
        if isinstance(reply, p.RatingReply):
            assert reply.query_id == query_id and len(reply.ratings) == len(segments)
        else:
            assert isinstance(reply, p.ErrorReply)
            assert reply.answerer == aid
            assert "limit 1" in reply.message and "retry" in reply.message

    after = client.ask(p.RatingQuery("after-burst", TEST_ENV, segments=(segments[0],)), aid)
    assert isinstance(after, p.RatingReply), after
    status = client.status(aid)
    assert status is not None
    errors, errors_before = status.details["errors"], before.details["errors"]
    assert isinstance(errors, dict) and isinstance(errors_before, dict)
    assert errors["overloaded"] - errors_before.get("overloaded", 0) == outcomes["overloaded"]


@pytest.mark.slow
def test_overloaded_replies_carry_the_query_id(
    overloadable: tuple[str, zenoh.Session], segments: list[p.Segment]
) -> None:
    aid, session = overloadable
    results = _burst(session, aid, segments)
    overloaded = {qid: r[0] for qid, r in results.items() if isinstance(r[0], p.ErrorReply)}
    assert overloaded, "the burst was not refused at all"
    assert {qid: e.query_id for qid, e in overloaded.items()} == {qid: qid for qid in overloaded}


@pytest.mark.slow
def test_one_query_at_a_time_is_never_overloaded(
    overloadable: tuple[str, zenoh.Session], segments: list[p.Segment]
) -> None:
    aid, session = overloadable
    client = FeedbackClient(session, TEST_ENV)
    outcomes: Counter[str] = Counter()
    done = threading.Event()

    def watch_status() -> None:  # a dashboard polling the status key (not a query: not counted as pending)
        while not done.is_set():
            client.status(aid, timeout=5)

    watcher = threading.Thread(target=watch_status)
    watcher.start()
    try:
        for i in range(300):
            reply = client.ask(p.RatingQuery(f"one-by-one-{i}", TEST_ENV, segments=(segments[i % 4],)), aid)
            outcomes[reply.code.value if isinstance(reply, p.ErrorReply) else "reply"] += 1
    finally:
        done.set()
        watcher.join()
    assert outcomes == {"reply": 300}


@pytest.mark.slow
def test_a_server_without_experts_rates_but_cannot_demonstrate_or_correct(
    tmp_path: Path, segments: list[p.Segment]
) -> None:
    aid = "it-no-experts"
    with running_server(tmp_path, aid, expert_dir=None, args=NO_EXPERTS) as server, open_session(server) as session:
        client = FeedbackClient(session, TEST_ENV)
        status = client.status(aid)
        assert status is not None
        assert status.details["experts"] == []
        assert status.details["calibration_sources"] == 1  # random behaviour only
        replies = {q.feedback_type: (q, client.ask(q, aid)) for q in one_query_per_type(TEST_ENV, segments, "ne")}
        for feedback_type, (query, reply) in replies.items():
            if feedback_type in (FeedbackType.DEMONSTRATION, FeedbackType.CORRECTION):
                assert isinstance(reply, p.ErrorReply), reply
                assert reply.code is ErrorCode.NO_EXPERT_AVAILABLE
                assert reply.query_id == query.query_id
                for word in (feedback_type.value, "expert", TEST_ENV, "--expert-dir"):
                    assert word in reply.message, reply.message
            else:
                assert not isinstance(reply, p.ErrorReply), reply
                assert reply.feedback_type is feedback_type and reply.query_id == query.query_id
        rating = replies[FeedbackType.RATING][1]
        assert isinstance(rating, p.RatingReply)
        assert len(rating.ratings) == 2 and all(r is not None and 1 <= r <= 10 for r in rating.ratings)
        after = client.status(aid)
        assert after is not None and after.details["errors"] == {"no_expert_available": 2}


@pytest.mark.slow
def test_a_server_of_sampled_cluster_preferences_names_the_two_clusters_it_compared(
    tmp_path: Path, segments: list[p.Segment]
) -> None:
    aid = "it-sampled-clusters"
    args = ("--descriptive-preference", "sampled-clusters", *NO_EXPERTS)
    with running_server(tmp_path, aid, expert_dir=None, args=args) as server, open_session(server) as session:
        client = FeedbackClient(session, TEST_ENV)
        status = client.status(aid)
        assert status is not None and status.details["descriptive_preference"] == "sampled-clusters"
        pairs = ((segments[0], segments[1]), (segments[2], segments[3]), (segments[3], segments[0]))
        query = p.DescriptivePreferenceQuery("it-sampled", TEST_ENV, pairs=pairs)
        reply = client.ask(query, aid)
        assert isinstance(reply, p.DescriptivePreferenceReply), reply
        for item in reply.preferences:
            assert item is not None and item.first_cluster is not None and item.second_cluster is not None
            assert item.first_cluster in item.first.cluster_ids and item.second_cluster in item.second.cluster_ids
            first, second = item.rewards  # the named clusters' judged rewards, not the regions'
            # beta 0: a side is preferred only if its cluster's reward is the higher (equal within the margin)
            assert item.preference is p.Preference.EQUAL or (item.preference is p.Preference.FIRST) == (first > second)
        assert p.encode(client.ask(query, aid)) == p.encode(reply)  # the same query: the same reply, remembered
