"""The same query gets the same answer at beta > 0 (issue 19, point 2): the draws were seeded by
the query id, but the noise width and the ``equal`` threshold came from the live rating window, so
a query asked again after other askers' segments had moved the window got other answers."""

from __future__ import annotations

from pathlib import Path

import zenoh

import protocol as p
from network.zenoh_config import MSGPACK
from simulation.segments import random_segments
from tests.support import TEST_ENV
from tests.support.servers import open_session, running_server


def _ask(session: zenoh.Session, query: p.Query) -> bytes:
    key = p.Keys().query(TEST_ENV, query.feedback_type, "same-answer")
    replies = list(session.get(key, payload=p.encode(query), encoding=MSGPACK, timeout=60))
    assert replies and replies[0].ok is not None
    return bytes(replies[0].ok.payload.to_bytes())


def test_a_query_asked_again_after_the_window_moved_gets_the_same_bytes(tiny_expert_dir: Path, tmp_path: Path) -> None:
    segments = random_segments(TEST_ENV, 240, 50, seed=21)
    pairs = tuple(zip(segments[:200:2], segments[1:200:2], strict=True))
    asked = p.ComparisonQuery("asked-twice", TEST_ENV, pairs=pairs)
    args = ("--workers", "1", "--beta", "0.5", "--rating-window", "300")  # a small window moves fast
    with (
        running_server(tmp_path, "same-answer", expert_dir=tiny_expert_dir, args=args) as server,
        open_session(server) as session,
    ):
        first = _ask(session, asked)
        for i in range(4):  # other askers' segments move the window: its std sets the noise and `equal`
            others = random_segments(TEST_ENV, 60, 10 + 10 * i, seed=100 + i)
            reply = p.decode(_ask(session, p.RatingQuery(f"other-{i}", TEST_ENV, segments=tuple(others))))
            assert isinstance(reply, p.RatingReply)
        again = _ask(session, asked)
    assert again == first
