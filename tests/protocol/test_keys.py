"""Zenoh key expressions of the protocol."""

from __future__ import annotations

import pytest

import protocol as p

KEYS = p.Keys()


def test_default_namespace_keys() -> None:
    assert p.DEFAULT_NAMESPACE == "rlhf" and KEYS.namespace == "rlhf"
    assert KEYS.query("Hopper-v5", p.FeedbackType.RATING, "a1") == "rlhf/query/Hopper-v5/rating/a1"
    assert KEYS.feedback(p.FeedbackType.DESCRIPTIVE_PREFERENCE) == "rlhf/feedback/descriptive_preference"
    assert KEYS.all_feedback() == "rlhf/feedback/*"
    assert KEYS.alive("Hopper-v5", "a1") == "rlhf/alive/Hopper-v5/a1"
    assert KEYS.all_alive("Hopper-v5") == "rlhf/alive/Hopper-v5/*"
    assert KEYS.status("Hopper-v5", "a1") == "rlhf/status/Hopper-v5/a1"


def test_query_keys_are_distinct_per_type_and_per_answerer() -> None:
    keys = {KEYS.query("e", t, a) for t in p.FeedbackType for a in ("a1", "a2")}
    assert len(keys) == 2 * len(p.FeedbackType)
    for t in p.FeedbackType:
        assert KEYS.query("e", t, "a1").split("/")[3] == t.value


def test_custom_namespace() -> None:
    keys = p.Keys("lab.b/run-2")
    assert keys.query("e", p.FeedbackType.COMPARISON, "x") == "lab.b/run-2/query/e/comparison/x"
    assert keys.all_feedback() == "lab.b/run-2/feedback/*"


@pytest.mark.parametrize("namespace", ["", "a//b", "/rlhf", "rlhf/", "rl*hf", "**", "a b", "a$b"])
def test_bad_namespace(namespace: str) -> None:
    with pytest.raises(p.ValidationError, match="namespace"):
        p.Keys(namespace)


@pytest.mark.parametrize("bad", ["", "*", "**", "a/b", "a b", "$x", "x" * 257])
def test_bad_ids_in_keys(bad: str) -> None:
    with pytest.raises(p.ValidationError, match="env_id"):
        KEYS.query(bad, p.FeedbackType.RATING, "a1")
    with pytest.raises(p.ValidationError, match="env_id"):
        KEYS.all_alive(bad)
    for make in (KEYS.alive, KEYS.status):
        with pytest.raises(p.ValidationError, match="answerer"):
            make("e", bad)
    with pytest.raises(p.ValidationError, match="answerer"):
        KEYS.query("e", p.FeedbackType.RATING, bad)


def test_answerer_of_inverts_every_per_answerer_key() -> None:
    for key in (
        KEYS.alive("e", "oracle-3"),
        KEYS.status("e", "oracle-3"),
        KEYS.query("e", p.FeedbackType.CORRECTION, "oracle-3"),
    ):
        assert KEYS.answerer_of(key) == "oracle-3"


def test_keys_are_valid_zenoh_key_expressions_and_wildcards_match() -> None:
    zenoh = pytest.importorskip("zenoh")
    alive = zenoh.KeyExpr(KEYS.alive("Hopper-v5", "a1"))
    assert zenoh.KeyExpr(KEYS.all_alive("Hopper-v5")).intersects(alive)
    assert not zenoh.KeyExpr(KEYS.all_alive("Walker2d-v5")).intersects(alive)
    all_feedback = zenoh.KeyExpr(KEYS.all_feedback())
    for t in p.FeedbackType:
        assert all_feedback.intersects(zenoh.KeyExpr(KEYS.feedback(t)))
        query = zenoh.KeyExpr(KEYS.query("Hopper-v5", t, "a1"))
        assert not all_feedback.intersects(query)
        assert not query.intersects(zenoh.KeyExpr(KEYS.query("Hopper-v5", t, "a2"))), "one key per answerer"
    assert str(zenoh.KeyExpr(KEYS.status("e", "a:1.b_c-d"))) == "rlhf/status/e/a:1.b_c-d"
