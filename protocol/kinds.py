"""One row per feedback type: what is asked, what comes back, and how a learner trains on it.

Everything that differs between the six types in shape rather than meaning is read from here: the
codec's tables, the query class of each type, item counts, which types ask about pairs, which need
behaviour (experts, or a person acting), and whether a learner regresses on the answers or compares
two sides. The meaning of each type (how the oracle answers it, how a person sees it, how a learner
turns it into labels) lives in each product's registry, keyed by ``FeedbackType``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from protocol.messages import (
    ComparisonQuery,
    ComparisonReply,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    FeedbackType,
    Query,
    RatingQuery,
    RatingReply,
    Reply,
)


class Asked(StrEnum):
    """What one item of a query is."""

    SEGMENT = "segments"
    """A segment (with its start state) to judge."""
    PAIR = "pairs"
    """Two segments to judge against each other."""
    START = "starts"
    """A start state to act from."""


class Training(StrEnum):
    """How a learner trains on an answered item."""

    REGRESSION = "regression"
    """A value to regress (a rating, a cluster's reward)."""
    PAIRWISE = "pairwise"
    """One side preferred over the other (a comparison, or behaviour better than another)."""


@dataclass(frozen=True)
class Kind:
    """The shape of one feedback type.

    Attributes:
        feedback_type: the type.
        query: its query class; ``query.<asked.value>`` holds the items.
        reply: its reply class; ``reply.<answered>`` holds one answer (or None) per item.
        asked: what one item of the query is.
        answered: the reply's items field.
        acting: answered with behaviour (an expert's or a person's), not a judgement.
        training: how a learner trains on it.
    """

    feedback_type: FeedbackType
    query: type[Query]
    reply: type[Reply]
    asked: Asked
    answered: str
    acting: bool
    training: Training

    @property
    def pair(self) -> bool:
        """Each item is a pair of segments."""
        return self.asked is Asked.PAIR

    @property
    def segments_per_item(self) -> int:
        """Segments a learner spends on one item (a demonstration's start comes from one segment)."""
        return 2 if self.pair else 1

    @property
    def query_kind(self) -> str:
        """The query's ``kind`` on the wire."""
        return f"{self.feedback_type.value}.query"

    @property
    def reply_kind(self) -> str:
        """The reply's ``kind`` on the wire."""
        return f"{self.feedback_type.value}.reply"


_ROWS = (
    Kind(FeedbackType.RATING, RatingQuery, RatingReply, Asked.SEGMENT, "ratings", False, Training.REGRESSION),
    Kind(FeedbackType.COMPARISON, ComparisonQuery, ComparisonReply, Asked.PAIR, "preferences", False,
         Training.PAIRWISE),
    Kind(FeedbackType.DEMONSTRATION, DemonstrationQuery, DemonstrationReply, Asked.START, "demonstrations", True,
         Training.PAIRWISE),
    Kind(FeedbackType.CORRECTION, CorrectionQuery, CorrectionReply, Asked.SEGMENT, "corrections", True,
         Training.PAIRWISE),
    Kind(FeedbackType.DESCRIPTION, DescriptionQuery, DescriptionReply, Asked.SEGMENT, "descriptions", False,
         Training.REGRESSION),
    Kind(FeedbackType.DESCRIPTIVE_PREFERENCE, DescriptivePreferenceQuery, DescriptivePreferenceReply, Asked.PAIR,
         "preferences", False, Training.PAIRWISE),
)  # fmt: skip

KINDS: dict[FeedbackType, Kind] = {row.feedback_type: row for row in _ROWS}
"""Every feedback type's row, in ``FeedbackType`` order."""

QUERY_TYPES: dict[FeedbackType, type[Query]] = {t: row.query for t, row in KINDS.items()}
"""The query class of each feedback type."""


def kind_of(message: Query | Reply, kinds: Mapping[Any, Kind] = KINDS) -> Kind:
    """The row of a query or reply (``KeyError`` for anything else); ``kinds``: another table (a test's)."""
    for kind in kinds.values():
        if type(message) is kind.query or type(message) is kind.reply:
            return kind
    raise KeyError(f"{type(message).__name__} is not a query or reply of a feedback type")


def asked_items(query: Query, kinds: Mapping[Any, Kind] = KINDS) -> tuple[object, ...]:
    """The items a query asks about (segments, pairs or start states)."""
    items: tuple[object, ...] = getattr(query, kind_of(query, kinds).asked.value)
    return items


def answered_items(reply: Reply, kinds: Mapping[Any, Kind] = KINDS) -> tuple[object, ...]:
    """A reply's answers, one per asked item (None where it skipped one)."""
    items: tuple[object, ...] = getattr(reply, kind_of(reply, kinds).answered)
    return items


def pair_types(kinds: Mapping[Any, Kind] = KINDS) -> tuple[Any, ...]:
    """Types whose items are pairs of segments."""
    return tuple(t for t, row in kinds.items() if row.pair)


def acting_types(kinds: Mapping[Any, Kind] = KINDS) -> tuple[Any, ...]:
    """Types answered with behaviour: the oracle needs experts, a person needs behaviours to choose or a drive."""
    return tuple(t for t, row in kinds.items() if row.acting)


PAIR_TYPES: tuple[FeedbackType, ...] = pair_types()
"""Types whose items are pairs of segments."""
ACTING_TYPES: tuple[FeedbackType, ...] = acting_types()
"""Types answered with behaviour: the oracle needs experts, a person needs behaviours to choose or a drive."""
AGENT_SEGMENT_TYPES: tuple[FeedbackType, ...] = tuple(t for t in FeedbackType if t not in ACTING_TYPES)
"""Types whose items are about the asker's own segments only (an acting type's set an answerer's behaviour
against them)."""


def parse_feedback_types(text: str) -> tuple[FeedbackType, ...]:
    """``rating,comparison`` (or ``all``) as feedback types, each once, in the order given.

    Raises:
        ValueError: an unknown name (the message lists the known ones), or none at all.
    """
    if text.strip() == "all":
        return tuple(FeedbackType)
    try:
        types = tuple(dict.fromkeys(FeedbackType(t.strip()) for t in text.split(",") if t.strip()))
    except ValueError as error:
        raise ValueError(f"{error}; known: {', '.join(t.value for t in FeedbackType)}, or all") from None
    if not types:
        raise ValueError("name at least one feedback type")
    return types


def feedback_type_names(types: tuple[FeedbackType, ...]) -> list[str]:
    """The names ``parse_feedback_types`` reads back."""
    return [t.value for t in types]
