"""Answerers reply on their own keys (issue 19, point 1): with the asker's key expression as the
reply key, a wildcard ``get`` over two oracles got one reply (Zenoh consolidates replies by key),
and a wildcard over a query's type chunk reached one of the six queryables."""

from __future__ import annotations

import json
from pathlib import Path

import zenoh

import protocol as p
from network.zenoh_config import MSGPACK, zenoh_config
from tests.support import TEST_ENV
from tests.support.servers import ServerProcess, running_server


def test_a_wildcard_get_hears_every_answerer_each_on_its_own_key(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[p.Segment]
) -> None:
    # The first oracle routes for the second, the asker is a client of it, as in a deployment (two
    # peers behind a router do not hear each other without gossip scouting, which is off).
    router = ("--workers", "1", "--mode", "router")
    with running_server(tmp_path / "a1", "a1", expert_dir=tiny_expert_dir, args=router) as first:
        joined = ("--workers", "1", "--connect", first.endpoint)
        with (
            running_server(tmp_path / "a2", "a2", expert_dir=tiny_expert_dir, args=joined),
            zenoh.open(zenoh_config("client", connect=[first.endpoint])) as session,
        ):
            keys = p.Keys()
            statuses = list(session.get(f"{keys.namespace}/status/{TEST_ENV}/*", timeout=10))
            assert sorted(str(r.ok.key_expr) for r in statuses if r.ok) == [
                keys.status(TEST_ENV, a) for a in ("a1", "a2")
            ]
            query = p.encode(p.RatingQuery("wild", TEST_ENV, segments=(segments[0],)))
            replies = list(
                session.get(f"{keys.namespace}/query/{TEST_ENV}/*/a1", payload=query, encoding=MSGPACK, timeout=30)
            )
            by_key = {str(r.ok.key_expr): p.decode(r.ok.payload.to_bytes()) for r in replies if r.ok}
            assert set(by_key) == {keys.query(TEST_ENV, t, "a1") for t in p.FeedbackType}
            assert isinstance(by_key[keys.query(TEST_ENV, p.FeedbackType.RATING, "a1")], p.RatingReply)
            others = [m for k, m in by_key.items() if not k.endswith("/rating/a1")]
            assert all(isinstance(m, p.ErrorReply) and m.code is p.ErrorCode.UNSUPPORTED_TYPE for m in others)


def test_the_status_reads_as_json_for_generic_zenoh_tools(oracle: ServerProcess, session: zenoh.Session) -> None:
    """Issue 19, point 6: ``z_get`` crashed on the msgpack status ("not an UTF8 error")."""
    key = p.Keys().status(TEST_ENV, oracle.answerer_id)
    replies = list(session.get(f"{key}?format=json", timeout=10))
    assert replies and replies[0].ok is not None
    assert str(replies[0].ok.encoding).startswith("application/json")
    status = json.loads(replies[0].ok.payload.to_bytes().decode("utf-8"))
    assert status["answerer"] == oracle.answerer_id and status["env_id"] == TEST_ENV
    assert len(status["details"]["rating_edges"]) == 11 and "workers_alive" in status["details"]
    plain = p.decode(next(iter(session.get(key, timeout=10))).ok.payload.to_bytes())  # type: ignore[union-attr]
    assert isinstance(plain, p.AnswererStatus)  # msgpack stays the default
