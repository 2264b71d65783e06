"""An asker believes only the answerers it was told to (issue 15): without access control any
session can declare itself an answerer, and a rogue was picked 3 times in 6 by the project's client."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

import protocol as p
from network.asker import FeedbackClient
from network.trust import TrustedAnswerers, UntrustedAnswererError
from network.zenoh_config import free_port, zenoh_config
from tests.support.answerers import ENV, Impostor, ScriptedAnswerer, rating_query


def test_entries_are_answerer_ids_and_zenoh_ids() -> None:
    trusted = TrustedAnswerers.parse(["oracle-a,oracle-b", "zid:ABC123"])
    assert trusted is not None
    assert trusted.answerer_ids == {"oracle-a", "oracle-b"} and trusted.zenoh_ids == {"abc123"}
    assert trusted.admits("oracle-a", "abc123") and not trusted.admits("oracle-a", "def456")
    assert not trusted.admits("rogue", "abc123") and not trusted.admits("oracle-a", None)
    assert TrustedAnswerers.parse([]) is None and TrustedAnswerers.parse([" , "]) is None
    with pytest.raises(ValueError, match="empty Zenoh id"):
        TrustedAnswerers.parse(["zid:"])
    only_ids = TrustedAnswerers.parse(["oracle-a"])
    assert only_ids is not None and only_ids.admits("oracle-a", None)


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session, zenoh.Session]]:
    """A router with the real answerer, the rogue and the asker as its clients."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        zenoh.open(zenoh_config("router", listen=[endpoint])),
        zenoh.open(zenoh_config("client", connect=[endpoint])) as real,
        zenoh.open(zenoh_config("client", connect=[endpoint])) as rogue,
        zenoh.open(zenoh_config("client", connect=[endpoint])) as asker,
    ):
        yield real, rogue, asker


def test_an_untrusted_answerer_is_never_picked(sessions: tuple[zenoh.Session, ...]) -> None:
    real, rogue, asker = sessions
    scripted = ScriptedAnswerer(real, lambda q, _: p.RatingReply(q.query_id, "scripted", ratings=(3, 4)))
    impostor = Impostor(rogue, "rogue")  # kept: a dropped Zenoh entity is undeclared
    time.sleep(0.5)
    anyone = FeedbackClient(asker, ENV)
    assert sorted(anyone.answerers()) == ["rogue", "scripted"]  # what a client without --answerers sees
    client = FeedbackClient(asker, ENV, trusted=TrustedAnswerers.parse(["scripted"]))
    picked = {client.pick(p.FeedbackType.RATING) for _ in range(6)}
    assert picked == {"scripted"}
    assert client.ask(rating_query("q1"), "scripted").ratings == (3, 4)  # type: ignore[union-attr]
    assert scripted.calls == 1 and impostor.entities


def test_a_session_claiming_a_trusted_id_is_refused_by_its_zenoh_id(sessions: tuple[zenoh.Session, ...]) -> None:
    real, rogue, asker = sessions
    scripted = ScriptedAnswerer(real, lambda q, _: p.RatingReply(q.query_id, "scripted", ratings=(3, 4)))
    impostor = Impostor(rogue, "scripted")  # the same answerer id, another session
    time.sleep(0.5)
    by_zid = FeedbackClient(asker, ENV, trusted=TrustedAnswerers.parse([f"zid:{real.info.zid()}"]))
    assert by_zid.status("scripted") is not None
    for i in range(6):  # whichever session's reply comes first, only the real one is believed
        assert by_zid.ask(rating_query(f"q{i}"), "scripted").ratings == (3, 4)  # type: ignore[union-attr]
    only_rogue = FeedbackClient(asker, ENV, trusted=TrustedAnswerers.parse([f"zid:{rogue.info.zid()}", "other"]))
    with pytest.raises(UntrustedAnswererError, match="not in --answerers"):
        only_rogue.ask(rating_query("q9"), "scripted")
    assert scripted.calls == 7 and impostor.entities
