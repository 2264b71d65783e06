"""Malformed and unanswerable queries to an ``oracle-server`` process over Zenoh, beyond the cases
every answerer must handle alike (those run in ``test_conformance.py``): size limits and fuzzing.
"""

from __future__ import annotations

import random
import time

import protocol as p
from network.asker import FeedbackClient
from oracle_server.ask import one_query_per_type
from protocol import ErrorCode, FeedbackType
from protocol.limits import MAX_MESSAGE_BYTES
from tests.support import TEST_ENV
from tests.support.bad_queries import BAD_REQUEST, CASES, PHYSICS_SIZE, QUERY_ID, base_query, tampered
from tests.support.messages import pack, to_wire
from tests.support.servers import MAIN_ANSWERER


def assert_still_serving(client: FeedbackClient, segments: list[p.Segment], tag: str) -> None:
    query = p.RatingQuery(f"after-{tag}", TEST_ENV, segments=(segments[2],))
    reply = client.ask(query, MAIN_ANSWERER, timeout=30)
    assert isinstance(reply, p.RatingReply), reply
    assert reply.query_id == query.query_id and len(reply.ratings) == 1


def test_the_cases_are_what_they_say(segments: list[p.Segment]) -> None:
    """The tampered payloads differ from a valid query only where intended (the valid one decodes)."""
    assert isinstance(p.decode(tampered(lambda w, s: None)(segments)), p.RatingQuery)
    assert len(segments[0].start.physics) == PHYSICS_SIZE  # type: ignore[arg-type]
    assert len({case.name for case in CASES}) == len(CASES)


def _padded(segments: list[p.Segment], total: int) -> bytes:
    """A rating query with an extra bin field ``padding`` that makes it exactly ``total`` bytes."""
    wire = to_wire(base_query(segments))
    wire["padding"] = bytes(70_000)  # bin32 from here on: 5 header bytes whatever the length
    size = len(pack(wire))
    wire["padding"] = bytes(70_000 + total - size)
    data = pack(wire)
    assert len(data) == total
    return data


def test_a_payload_over_the_message_limit_is_refused_before_parsing(
    client: FeedbackClient, segments: list[p.Segment]
) -> None:
    # Zenoh delivers a payload of this size (it has no 16 MiB limit of its own): the answerer must
    # refuse it by its length, before parsing, with a bad_request that says so.
    reply = client.ask_bytes(_padded(segments, MAX_MESSAGE_BYTES + 1), FeedbackType.RATING, MAIN_ANSWERER, timeout=60)
    assert isinstance(reply, p.ErrorReply), reply
    assert reply.code is BAD_REQUEST
    assert reply.query_id == "unknown"  # the length is checked before anything is parsed
    assert f"{MAX_MESSAGE_BYTES + 1} bytes" in reply.message and "limit" in reply.message
    assert_still_serving(client, segments, "over-the-limit")


def test_a_payload_of_exactly_the_message_limit_is_parsed(client: FeedbackClient, segments: list[p.Segment]) -> None:
    reply = client.ask_bytes(_padded(segments, MAX_MESSAGE_BYTES), FeedbackType.RATING, MAIN_ANSWERER, timeout=60)
    assert isinstance(reply, p.ErrorReply), reply
    assert (reply.code, reply.query_id) == (BAD_REQUEST, QUERY_ID)
    assert "unknown field" in reply.message and "padding" in reply.message
    assert_still_serving(client, segments, "at-the-limit")


def test_randomly_corrupted_queries_never_get_an_internal_error(
    client: FeedbackClient, segments: list[p.Segment]
) -> None:
    """Byte flips in valid queries of every type: each gets exactly one reply or error reply, never
    ``internal``, and the server keeps serving."""
    rng = random.Random(1234)
    queries = one_query_per_type(TEST_ENV, segments, "fuzz")
    outcomes: dict[str, int] = {}
    for i in range(150):
        query = queries[i % len(queries)]
        data = bytearray(p.encode(query))
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        reply = client.ask_bytes(bytes(data), query.feedback_type, MAIN_ANSWERER, timeout=30)
        label = reply.code.value if isinstance(reply, p.ErrorReply) else "reply"
        outcomes[label] = outcomes.get(label, 0) + 1
        assert not (isinstance(reply, p.ErrorReply) and reply.code is ErrorCode.INTERNAL), (i, reply)
        if not isinstance(reply, p.ErrorReply):
            assert reply.feedback_type is query.feedback_type, (i, reply)
    assert outcomes.get("reply", 0) + outcomes.get("segment_does_not_replay", 0) + outcomes.get("bad_request", 0) > 0
    assert_still_serving(client, segments, "fuzz")


def test_the_error_replies_are_counted_in_the_status(client: FeedbackClient, segments: list[p.Segment]) -> None:
    def bad_requests() -> int:
        status = client.status(MAIN_ANSWERER)
        assert status is not None
        errors = status.details["errors"]
        assert isinstance(errors, dict)
        return int(errors.get("bad_request", 0))

    before = bad_requests()
    for case in CASES[:3]:
        assert case.code is BAD_REQUEST
        client.ask_bytes(case.build(segments), case.key, MAIN_ANSWERER)
    # The count is updated just after the error reply goes out: give it a moment.
    deadline = time.monotonic() + 5
    while (count := bad_requests()) < before + 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert count == before + 3
