"""The dispatcher over real Zenoh sessions on 127.0.0.1, against a scripted answerer.

The scripted answerer speaks the protocol the way a labelling front-end would (liveliness token,
status key, one query key per type) and answers from a script: overloaded first, a bad-request
error, or ratings. No oracle is needed to test retries, failures and ``feedback/*`` handling.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh

import protocol as p
from learner_client.feedback.dispatcher import QueryDispatcher
from learner_client.feedback.records import FeedbackStore, Origin, QueryStatus
from network.trust import TrustedAnswerers
from tests.support.answerers import ENV, FAST, Answers, ScriptedAnswerer, rating_query, wait_until


def test_overloaded_is_retried_then_answered(sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path) -> None:
    learner, answerer_session = sessions

    def script(query: p.RatingQuery, call: int) -> object:
        if call == 1:
            return p.ErrorReply(query.query_id, "scripted", p.ErrorCode.OVERLOADED, "busy")
        return p.RatingReply(query.query_id, "scripted", ratings=(3, None))

    answerer = ScriptedAnswerer(answerer_session, script)
    store = FeedbackStore(tmp_path / "f.sqlite")
    answers = Answers()
    dispatcher = QueryDispatcher(learner, ENV, store, answers, config=FAST)
    try:
        dispatcher.submit(rating_query("q-overload"), items=2)
        assert answers.event.wait(15), "never answered"
        wait_until(lambda: dispatcher.pending() == 0)
        assert answerer.calls == 2
        assert dispatcher.stats.retried == 1 and dispatcher.stats.answered == 1
        assert dispatcher.stats.errors == {"overloaded": 1}
        assert store.status_of("q-overload") is QueryStatus.ANSWERED
        ((query, reply),) = answers.got
        assert query.query_id == "q-overload" and isinstance(reply, p.RatingReply) and reply.ratings == (3, None)
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def test_a_bad_request_fails_at_once_and_gives_its_budget_back(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, answerer_session = sessions
    answerer = ScriptedAnswerer(
        answerer_session, lambda q, _: p.ErrorReply(q.query_id, "scripted", p.ErrorCode.BAD_REQUEST, "no")
    )
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, ENV, store, Answers(), config=FAST)
    try:
        dispatcher.submit(rating_query("q-bad", n=3), items=3)
        wait_until(lambda: store.status_of("q-bad") is QueryStatus.FAILED)
        assert answerer.calls == 1  # not retried: the query itself is wrong
        assert dispatcher.stats.failed == 1 and dispatcher.stats.failed_items == 3
        wait_until(lambda: dispatcher.pending() == 0)
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def test_no_answerer_is_retried_past_any_try_count_until_its_deadline(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, _ = sessions
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, ENV, store, Answers(), config=replace(FAST, deadline_s=2.0))
    try:
        started = time.monotonic()
        dispatcher.submit(rating_query("q-nobody"), items=2)
        wait_until(lambda: store.status_of("q-nobody") is QueryStatus.FAILED, timeout=30)
        assert time.monotonic() - started >= 2.0  # its deadline, not a number of tries
        assert store.attempts("q-nobody") > FAST.max_attempts  # absence does not count against the answerer
        assert dispatcher.stats.failed_items == 2
    finally:
        dispatcher.close()
        store.close()


def test_internal_errors_of_a_present_answerer_fail_the_query_after_max_attempts(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, answerer_session = sessions
    answerer = ScriptedAnswerer(
        answerer_session, lambda q, _: p.ErrorReply(q.query_id, "scripted", p.ErrorCode.INTERNAL, "crashed")
    )
    store = FeedbackStore(tmp_path / "f.sqlite")
    dispatcher = QueryDispatcher(learner, ENV, store, Answers(), config=FAST)
    try:
        dispatcher.submit(rating_query("q-poison"), items=2)
        wait_until(lambda: store.status_of("q-poison") is QueryStatus.FAILED)
        assert answerer.calls == FAST.max_attempts  # bounded: the query may be what makes it fail
        assert dispatcher.stats.errors == {"internal": FAST.max_attempts} and dispatcher.stats.failed_items == 2
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def test_a_resumed_query_past_its_deadline_fails_at_once(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    learner, answerer_session = sessions
    answerer = ScriptedAnswerer(answerer_session, lambda q, _: p.RatingReply(q.query_id, "scripted", (3, 4)))
    store = FeedbackStore(tmp_path / "f.sqlite")
    store.add_query(rating_query("q-old"), 2, Origin.OWN)  # logged by an earlier run
    dispatcher = QueryDispatcher(learner, ENV, store, Answers(), config=replace(FAST, deadline_s=0.5))
    try:
        time.sleep(0.6)
        dispatcher.resend(rating_query("q-old"), items=2)
        wait_until(lambda: store.status_of("q-old") is QueryStatus.FAILED)
        assert answerer.calls == 0  # its deadline counts from when it was first logged
        assert "deadline" in (store.last_error("q-old") or "") and dispatcher.stats.failed == 1
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def record(query: p.Query, reply: p.Reply, env_id: str = ENV) -> bytes:
    return p.encode(p.FeedbackRecord(env_id, query, reply, time.time(), 0.01))


@pytest.mark.parametrize("share", [False, True])
def test_feedback_records_recover_own_answers_and_share_others(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path, share: bool
) -> None:
    learner, publisher_session = sessions
    store = FeedbackStore(tmp_path / "f.sqlite")
    answers = Answers()
    dispatcher = QueryDispatcher(learner, ENV, store, answers, share=share, config=FAST)
    publisher = publisher_session.declare_publisher(
        p.Keys().feedback(p.FeedbackType.RATING), congestion_control=zenoh.CongestionControl.BLOCK
    )
    try:
        time.sleep(0.5)  # the subscriber's declaration reaches the publisher's peer
        own = rating_query("q-own")
        store.add_query(own, 2, Origin.OWN)  # sent, its direct reply lost
        publisher.put(b"\x00 not msgpack")  # ignored, nothing breaks
        publisher.put(record(rating_query("q-other-env"), p.RatingReply("q-other-env", "o", (1, 2)), env_id="Ant-v5"))
        publisher.put(record(own, p.RatingReply("q-own", "oracle", (4, 5))))
        publisher.put(record(rating_query("q-theirs"), p.RatingReply("q-theirs", "oracle", (6, 7))))
        wait_until(lambda: dispatcher.stats.recovered == 1)
        if share:
            wait_until(lambda: dispatcher.stats.shared == 1)
        else:
            time.sleep(0.5)
        ids = [q.query_id for q, _ in answers.got]
        assert ids == (["q-own", "q-theirs"] if share else ["q-own"])
        assert store.status_of("q-own") is QueryStatus.ANSWERED
        assert store.status_of("q-theirs") is (QueryStatus.ANSWERED if share else None)
        assert store.status_of("q-other-env") is None
    finally:
        publisher.undeclare()
        dispatcher.close()
        store.close()


def test_with_trusted_answerers_others_are_never_asked_and_their_records_refused(
    sessions: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    """Issue 15: ``--answerers``. The scripted answerer is live and serves ratings, but only
    "oracle" is trusted: the query waits for it, and records from "scripted" are not used."""
    learner, other = sessions
    answerer = ScriptedAnswerer(other, lambda q, _: p.RatingReply(q.query_id, "scripted", ratings=(1, 1)))
    store = FeedbackStore(tmp_path / "f.sqlite")
    answers = Answers()
    trusted = TrustedAnswerers.parse(["oracle"])
    dispatcher = QueryDispatcher(learner, ENV, store, answers, share=True, config=FAST, trusted=trusted)
    publisher = other.declare_publisher(p.Keys().feedback(p.FeedbackType.RATING))
    try:
        time.sleep(0.5)
        dispatcher.submit(rating_query("q-waits"), items=2)
        own = rating_query("q-lost")
        store.add_query(own, 2, Origin.OWN)
        publisher.put(record(own, p.RatingReply("q-lost", "scripted", (9, 9))))  # a forged recovery
        publisher.put(record(rating_query("q-shared"), p.RatingReply("q-shared", "scripted", (9, 9))))
        publisher.put(record(rating_query("q-real"), p.RatingReply("q-real", "oracle", (2, 3))))
        wait_until(lambda: dispatcher.stats.shared == 1 and dispatcher.stats.refused_records == 2)
        time.sleep(1.0)  # several planning rounds: the untrusted answerer is still never asked
        assert answerer.calls == 0 and store.status_of("q-waits") is QueryStatus.PENDING
        assert [q.query_id for q, _ in answers.got] == ["q-real"]
        assert store.status_of("q-lost") is QueryStatus.PENDING and store.status_of("q-shared") is None
    finally:
        publisher.undeclare()
        dispatcher.close()
        answerer.close()
        store.close()
