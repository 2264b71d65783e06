"""The asking client names its asker in the selector (issue 14): answerers share work per asker."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh

import protocol as p
from learner_client.feedback.process import asker_name
from network.asker import FeedbackClient
from network.zenoh_config import MSGPACK, free_port, zenoh_config
from tests.support import TEST_ENV


def test_queries_carry_the_askers_name_and_a_run_keeps_its_name(tmp_path: Path) -> None:
    port, heard = free_port(), []
    error = p.ErrorReply(query_id="q", answerer="a", code=p.ErrorCode.OVERLOADED, message="busy")

    def answer(query: zenoh.Query) -> None:
        heard.append(query.parameters.get("asker"))
        query.reply(query.key_expr, p.encode(error), encoding=MSGPACK)

    with zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])) as server:
        server.declare_queryable(p.Keys().query(TEST_ENV, p.FeedbackType.RATING, "a"), answer)
        with zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
            time.sleep(0.5)
            for asker in ("learner-1", None):
                FeedbackClient(session, TEST_ENV, asker=asker).ask_bytes(b"x", p.FeedbackType.RATING, "a", timeout=5)
    assert heard == ["learner-1", None]
    assert asker_name(tmp_path / "run") == asker_name(tmp_path / "run") != asker_name(tmp_path / "other")
    assert asker_name(tmp_path / "run").startswith("learner-")
