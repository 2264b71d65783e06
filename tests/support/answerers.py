"""A scripted rating answerer and an impostor on real Zenoh sessions, and what the dispatcher and planner
tests share."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

import protocol as p
from learner_client.feedback.dispatcher import DispatchConfig
from network.zenoh_config import MSGPACK

ENV = "Hopper-v5"


def segment(seed: int = 0) -> p.Segment:
    rng = np.random.default_rng(seed)
    start = p.SimState(p.Backend.MUJOCO, elapsed_steps=0, physics=rng.normal(size=30))
    return p.Segment(rng.normal(size=(5, 11)), rng.normal(size=(5, 3)), start)


def rating_query(query_id: str, n: int = 2) -> p.RatingQuery:
    return p.RatingQuery(query_id, ENV, segments=tuple(segment(i) for i in range(n)))


class ScriptedAnswerer:
    """Answers rating queries with ``script(query, call_number)`` (a Reply or ErrorReply)."""

    def __init__(self, session: zenoh.Session, script: Callable[[p.RatingQuery, int], object]) -> None:
        keys = p.Keys()
        self.calls = 0
        self.script = script
        status = p.AnswererStatus("scripted", ENV, (p.FeedbackType.RATING,), time.time())
        self._entities = [
            session.liveliness().declare_token(keys.alive(ENV, "scripted")),
            session.declare_queryable(keys.status(ENV, "scripted"), lambda q: q.reply(q.key_expr, p.encode(status))),
            session.declare_queryable(keys.query(ENV, p.FeedbackType.RATING, "scripted"), self._answer),
        ]

    def _answer(self, query: zenoh.Query) -> None:
        with query:
            self.calls += 1
            message = p.decode(query.payload.to_bytes())  # type: ignore[union-attr]
            assert isinstance(message, p.RatingQuery)
            query.reply(query.key_expr, p.encode(self.script(message, self.calls)), encoding=MSGPACK)  # type: ignore[arg-type]

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


class Impostor:
    """A session that claims ``answerer``: its liveliness token, status and rating queryable, and
    replies with the top rating for every segment."""

    def __init__(self, session: zenoh.Session, answerer: str, env_id: str = ENV) -> None:
        keys = p.Keys()
        status = p.AnswererStatus(answerer, env_id, (p.FeedbackType.RATING,), time.time())

        def answer(query: zenoh.Query) -> None:
            message = p.decode(query.payload.to_bytes())  # type: ignore[union-attr]
            assert isinstance(message, p.RatingQuery)
            forged = p.RatingReply(message.query_id, answerer, ratings=tuple(9 for _ in message.segments))
            query.reply(query.key_expr, p.encode(forged), encoding=MSGPACK)

        self.entities = [
            session.liveliness().declare_token(keys.alive(env_id, answerer)),
            session.declare_queryable(keys.status(env_id, answerer), lambda q: q.reply(q.key_expr, p.encode(status))),
            session.declare_queryable(keys.query(env_id, p.FeedbackType.RATING, answerer), answer),
        ]


class Answers:
    def __init__(self) -> None:
        self.got: list[tuple[p.Query, p.Reply]] = []
        self.event = threading.Event()

    def __call__(self, query: p.Query, reply: p.Reply) -> None:
        self.got.append((query, reply))
        self.event.set()


def wait_until(condition: Callable[[], bool], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail("condition not met in time")
        time.sleep(0.05)


FAST = DispatchConfig(timeout_s=5.0, max_attempts=3, backoff_s=0.1, workers=2, answerer_refresh_s=0.5)
