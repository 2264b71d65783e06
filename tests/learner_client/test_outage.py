"""An oracle outage longer than any fixed number of asks: the learner's dispatcher against a real
``oracle-server`` that is stopped, the learner restarted meanwhile, and the oracle started again on
the same port. The pending query must be answered under its own id, never failed and asked anew.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

import protocol as p
from learner_client.feedback.dispatcher import DispatchConfig, QueryDispatcher
from learner_client.feedback.records import FeedbackStore, QueryStatus, item_count
from network import processes
from network.zenoh_config import zenoh_config
from simulation.segments import random_segments
from tests.support import TEST_ENV
from tests.support.answerers import Answers, wait_until
from tests.support.servers import DEBUG, SMALL_SERVER, ServerProcess, start_server, stop_server, wait_ready

pytestmark = pytest.mark.slow

OUTAGE_S = 10.0
"""Each of the two halves of the outage (before and after the learner's restart): together longer
than five asks with the default backoff (1 + 2 + 4 + 8 s), the window after which a query used to fail."""
CONFIG = DispatchConfig(timeout_s=5.0, workers=2, answerer_refresh_s=0.5)
"""The learner's defaults (backoff, retry bounds, deadline), with shorter asks."""


def restart(server: ServerProcess) -> ServerProcess:
    """The same ``oracle-server`` (answerer id, state, port) started again; not ready yet."""
    command = processes.oracle_command(TEST_ENV, port=server.port, answerer_id=server.answerer_id, expert_dir=None,
                                       state_dir=server.workdir / "state", extra=[*SMALL_SERVER, "--workers", "2"],
                                       interpreter_options=DEBUG)  # fmt: skip
    process = processes.spawn(command, log_path=server.log_path, cwd=server.workdir)
    return ServerProcess(process, server.port, server.answerer_id, server.log_path, server.workdir)


def test_a_pending_query_outlives_an_oracle_outage_and_a_learner_restart(tmp_path: Path) -> None:
    query = p.RatingQuery("q-outage", TEST_ENV, segments=tuple(random_segments(TEST_ENV, 2, 10, seed=3)))
    server = start_server(tmp_path / "oracle", "outage-oracle", expert_dir=None)
    try:
        wait_ready(server)
        assert stop_server(server) == 0
        # the learner asks while the oracle is down, then stops with the query pending
        with zenoh.open(zenoh_config("peer", connect=[server.endpoint])) as session:
            store = FeedbackStore(tmp_path / "feedback.sqlite")
            dispatcher = QueryDispatcher(session, TEST_ENV, store, Answers(), config=CONFIG)
            dispatcher.submit(query, item_count(query))
            time.sleep(OUTAGE_S)
            dispatcher.close()
            store.close()
        # restarted, it re-sends what the log holds as pending, as the feedback process does
        answers = Answers()
        with zenoh.open(zenoh_config("peer", connect=[server.endpoint])) as session:
            store = FeedbackStore(tmp_path / "feedback.sqlite")
            dispatcher = QueryDispatcher(session, TEST_ENV, store, answers, config=CONFIG)
            try:
                (pending,) = store.pending()
                dispatcher.resend(pending, item_count(pending))
                time.sleep(OUTAGE_S)
                asks = store.attempts(query.query_id)
                assert store.status_of(query.query_id) is QueryStatus.PENDING, f"after {asks} asks"
                assert asks >= 5, asks  # as many asks as used to fail a query, all under the same id
                server = restart(server)
                wait_ready(server)
                wait_until(lambda: store.status_of(query.query_id) is QueryStatus.ANSWERED, timeout=60)
                wait_until(lambda: dispatcher.pending() == 0)
                ((asked, reply),) = answers.got  # answered once, under its own id
                assert asked.query_id == reply.query_id == query.query_id
                assert isinstance(reply, p.RatingReply) and len(reply.ratings) == 2
                assert [q.query_id for q in store.pending()] == [] and dispatcher.stats.failed == 0
                assert store.counts() == {(p.FeedbackType.RATING, QueryStatus.ANSWERED): 2}  # no item asked anew
            finally:
                dispatcher.close()
                store.close()
    finally:
        if server.process.poll() is None:
            assert stop_server(server) == 0, server.log()
