"""The protocol's conformance suite, run against every answerer: the simulated oracle and the
labelling server answered by a scripted person (over the page's own API).

Both must give replies of the same form (message class, query id, answerer, one item per asked
item, item types, shapes, start states, value ranges), publish every answered query on
``feedback/<type>``, announce themselves the same way, and give the same error reply (code, query
id, the words naming the problem) to every bad query in ``bad_queries.CASES``, serving on after each.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

import protocol as p
from network.asker import FeedbackClient
from oracle_server.ask import one_query_per_type
from protocol import FeedbackType, Keys
from simulation.simulators import make_simulator, replay
from tests.support import TEST_ENV
from tests.support.bad_queries import CASES, Bad
from tests.support.people import ScriptedPerson
from tests.support.servers import ServerProcess, open_session, running_labelling_server, running_server

pytestmark = pytest.mark.slow

REPLY_TYPES = {
    FeedbackType.RATING: p.RatingReply,
    FeedbackType.COMPARISON: p.ComparisonReply,
    FeedbackType.DEMONSTRATION: p.DemonstrationReply,
    FeedbackType.CORRECTION: p.CorrectionReply,
    FeedbackType.DESCRIPTION: p.DescriptionReply,
    FeedbackType.DESCRIPTIVE_PREFERENCE: p.DescriptivePreferenceReply,
}


@dataclass
class Answerer:
    server: ServerProcess
    client: FeedbackClient
    records: list[p.FeedbackRecord]
    person: ScriptedPerson | None

    @property
    def aid(self) -> str:
        return self.server.answerer_id


@pytest.fixture(scope="module", params=["oracle", "labelling"])
def answerer(
    request: pytest.FixtureRequest, tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Answerer]:
    workdir = tmp_path_factory.mktemp(f"conformance-{request.param}")
    if request.param == "oracle":
        context = running_server(workdir, "conf-oracle", expert_dir=tiny_expert_dir)
    else:
        context = running_labelling_server(workdir, "conf-people", expert_dir=tiny_expert_dir)
    with context as server, open_session(server) as session:
        records: list[p.FeedbackRecord] = []
        lock = threading.Lock()

        def on_record(sample: zenoh.Sample) -> None:
            record = p.decode(sample.payload.to_bytes())
            assert isinstance(record, p.FeedbackRecord)
            with lock:
                records.append(record)

        subscriber = session.declare_subscriber(Keys().all_feedback(), on_record)
        person = None
        if server.web_port is not None:
            person = ScriptedPerson(server.web_url, load_clips=True)
            person.start()
        try:
            yield Answerer(server, FeedbackClient(session, TEST_ENV), records, person)
        finally:
            if person is not None:
                person.stop.set()
                person.join(timeout=10)
                assert not person.errors, person.errors
            subscriber.undeclare()


def test_it_announces_itself_and_serves_all_six_types(answerer: Answerer) -> None:
    found = answerer.client.answerers()
    assert answerer.aid in found
    status = found[answerer.aid]
    assert status.env_id == TEST_ENV and set(status.feedback_types) == set(FeedbackType)
    assert {"replies", "errors", "latency", "pending"} <= set(status.details)


def _same_start(a: p.SimState, b: p.SimState) -> bool:
    return a.backend is b.backend and a.elapsed_steps == b.elapsed_steps and np.array_equal(a.physics, b.physics)  # type: ignore[arg-type]


def _check_segment(segment: p.Segment, start: p.SimState, most_steps: int) -> None:
    assert _same_start(segment.start, start), "behaviour from the given start state"
    assert 1 <= len(segment) <= most_steps
    sim = make_simulator(TEST_ENV)
    try:
        replay(sim, segment, rtol=1e-5, atol=1e-5)  # exactly what the simulator does
    finally:
        sim.close()


def _check_description(description: p.Description, segment: p.Segment) -> None:
    assert description.assignments.shape == (len(segment),)
    assert description.mean_observations.shape[1:] == segment.observations.shape[1:]
    assert description.mean_actions.shape[1:] == segment.actions.shape[1:]
    assert np.isfinite(description.rewards).all()


def test_every_type_gets_a_reply_of_the_same_form(answerer: Answerer, segments: list[p.Segment]) -> None:
    a, b = segments[0], segments[1]
    for query in one_query_per_type(TEST_ENV, segments, f"form-{answerer.aid}"):
        reply = answerer.client.ask(query, answerer.aid, timeout=180)
        assert isinstance(reply, REPLY_TYPES[query.feedback_type]), reply
        assert (reply.query_id, reply.answerer) == (query.query_id, answerer.aid)
        if isinstance(reply, p.RatingReply):
            assert len(reply.ratings) == 2 and all(r is None or 1 <= r <= 10 for r in reply.ratings)
        elif isinstance(reply, p.ComparisonReply):
            assert len(reply.preferences) == 1 and reply.preferences[0] in (*p.Preference, None)
        elif isinstance(reply, p.DemonstrationReply):
            assert len(reply.demonstrations) == 1 and reply.demonstrations[0] is not None
            _check_segment(reply.demonstrations[0], a.start, len(a))
        elif isinstance(reply, p.CorrectionReply):
            assert len(reply.corrections) == 1 and reply.corrections[0] is not None
            corrected = reply.corrections[0].segment
            if corrected is not None:
                _check_segment(corrected, a.start, len(a))
        elif isinstance(reply, p.DescriptionReply):
            assert len(reply.descriptions) == 1 and reply.descriptions[0] is not None
            _check_description(reply.descriptions[0], a)
        elif isinstance(reply, p.DescriptivePreferenceReply):
            assert len(reply.preferences) == 1 and reply.preferences[0] is not None
            judged = reply.preferences[0]
            assert judged.preference in p.Preference
            _check_description(judged.first, a)
            _check_description(judged.second, b)
    deadline = time.monotonic() + 10
    wanted = {f"form-{answerer.aid}-{t.value}" for t in FeedbackType}
    while not wanted <= {r.query.query_id for r in answerer.records} and time.monotonic() < deadline:
        time.sleep(0.05)
    published = {r.query.query_id: r for r in answerer.records}
    assert wanted <= set(published), "every answered query is published on feedback/<type>"
    assert all(published[q].reply.answerer == answerer.aid for q in wanted)


def test_a_query_sent_again_gets_the_same_reply(answerer: Answerer, segments: list[p.Segment]) -> None:
    """An asker that lost a reply re-sends the query under its id and gets the same answer (the oracle's
    noise is seeded by the id; people are not asked again)."""

    def answered() -> object:
        status = answerer.client.status(answerer.aid)
        assert status is not None
        return status.details.get("answered_items", status.details.get("answered"))

    query = p.RatingQuery(f"again-{answerer.aid}", TEST_ENV, segments=(segments[3],))
    first = answerer.client.ask(query, answerer.aid, timeout=120)
    before = answered()
    second = answerer.client.ask(query, answerer.aid, timeout=120)
    assert isinstance(first, p.RatingReply) and first == second
    if answerer.person is not None:
        assert answered() == before, "nobody was asked again"
    time.sleep(0.5)
    published = [r for r in answerer.records if r.query.query_id == query.query_id]
    assert len(published) == 1, "published once"


@pytest.mark.parametrize("case", CASES, ids=lambda case: case.name)
def test_bad_input_gets_the_same_error_reply_and_the_answerer_goes_on(
    answerer: Answerer, segments: list[p.Segment], case: Bad
) -> None:
    reply = answerer.client.ask_bytes(case.build(segments), case.key, answerer.aid, timeout=60)
    assert isinstance(reply, p.ErrorReply), reply
    assert (reply.code, reply.query_id, reply.answerer) == (case.code, case.query_id, answerer.aid), reply
    missing = [word for word in case.words if word not in reply.message]
    assert not missing, f"{reply.message!r} does not mention {missing}"
    query = p.RatingQuery(f"after-{case.name}", TEST_ENV, segments=(segments[2],))
    after = answerer.client.ask(query, answerer.aid, timeout=120)
    assert isinstance(after, p.RatingReply) and len(after.ratings) == 1, after
