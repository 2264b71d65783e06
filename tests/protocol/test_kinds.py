"""The kinds table: one row per feedback type, from which the codec and the type sets are derived."""

from __future__ import annotations

import dataclasses
import typing

import pytest

import protocol as p
from protocol import codec, wire_structs
from protocol.kinds import KINDS, Asked, Training, answered_items, asked_items, kind_of
from tests.support.messages import MESSAGES, Make


def test_every_feedback_type_has_one_row_in_enum_order() -> None:
    assert list(KINDS) == list(p.FeedbackType)
    assert all(kind.feedback_type is t for t, kind in KINDS.items())


@pytest.mark.parametrize("kind", list(KINDS.values()), ids=lambda k: k.feedback_type.value)
def test_a_row_names_real_fields_and_its_wire_structs(kind: p.Kind) -> None:
    query_fields = {f.name: f for f in dataclasses.fields(kind.query)}
    reply_fields = {f.name for f in dataclasses.fields(kind.reply)}
    assert kind.asked.value in query_fields and kind.answered in reply_fields
    hints = typing.get_type_hints(kind.query)
    assert str(hints[kind.asked.value]).startswith("tuple[")
    assert kind.query(query_id="q", env_id="e", **_items(kind)).feedback_type is kind.feedback_type
    structs = [c for c in vars(wire_structs).values() if isinstance(c, type) and hasattr(c, "__struct_config__")]
    tags = {cls.__struct_config__.tag for cls in structs}
    assert {kind.query_kind, kind.reply_kind} <= tags, "the fast path has a struct for each"
    assert codec.QUERY_KINDS[kind.feedback_type] == kind.query_kind


def _items(kind: p.Kind) -> dict[str, object]:
    segment = Make.segment()
    item: object = {Asked.SEGMENT: segment, Asked.PAIR: (segment, segment), Asked.START: segment.start}[kind.asked]
    extra = {"horizon": 3} if kind.feedback_type is p.FeedbackType.DEMONSTRATION else {}
    return {kind.asked.value: (item,), **extra}


def test_the_derived_sets_match_the_paper() -> None:
    assert p.PAIR_TYPES == (p.FeedbackType.COMPARISON, p.FeedbackType.DESCRIPTIVE_PREFERENCE)
    assert p.ACTING_TYPES == (p.FeedbackType.DEMONSTRATION, p.FeedbackType.CORRECTION)
    regression = {t for t, k in KINDS.items() if k.training is Training.REGRESSION}
    assert regression == {p.FeedbackType.RATING, p.FeedbackType.DESCRIPTION}
    assert p.QUERY_TYPES[p.FeedbackType.RATING] is p.RatingQuery


FEEDBACK_MESSAGES = [(n, m) for n, m in MESSAGES if n.split("/")[0].endswith((".query", ".reply"))]


@pytest.mark.parametrize(("name", "make"), FEEDBACK_MESSAGES, ids=[n for n, _ in FEEDBACK_MESSAGES])
def test_kind_of_and_the_items_of_every_message(name: str, make: typing.Callable[[], typing.Any]) -> None:
    message = make()
    kind = kind_of(message)
    assert name.split(".")[0] == kind.feedback_type.value
    items = asked_items(message) if name.split("/")[0].endswith(".query") else answered_items(message)
    assert isinstance(items, tuple)


def test_kind_of_refuses_what_is_not_a_query_or_reply() -> None:
    with pytest.raises(KeyError, match="ErrorReply"):
        kind_of(p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, "x"))  # type: ignore[arg-type]


def test_feedback_type_names_parse_with_all_and_each_once() -> None:
    from protocol.kinds import feedback_type_names, parse_feedback_types

    assert parse_feedback_types("all") == tuple(p.FeedbackType)
    both = parse_feedback_types(" comparison,rating,comparison ")
    assert both == (p.FeedbackType.COMPARISON, p.FeedbackType.RATING)
    assert parse_feedback_types(",".join(feedback_type_names(both))) == both
    with pytest.raises(ValueError, match="'ranking' is not a valid FeedbackType; known: rating"):
        parse_feedback_types("ranking")
    with pytest.raises(ValueError, match="name at least one"):
        parse_feedback_types(" , ")
