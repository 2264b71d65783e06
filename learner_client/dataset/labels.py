"""One table per feedback type: one row per answered item, its label as plain columns, and the
segments it is about by their ``segment_id`` in ``segments.parquet``."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import pyarrow as pa

from learner_client.dataset.columns import Column, description_columns, start_columns, table
from learner_client.dataset.segments import Role, segment_id
from learner_client.feedback.answer_labels import ItemLabel, item_labels
from learner_client.feedback.records import Answered
from protocol import (
    Correction,
    DemonstrationQuery,
    Description,
    DescriptivePreference,
    FeedbackType,
    Segment,
)
from protocol.kinds import answered_items


@dataclass(frozen=True)
class ItemRow:
    """One answered item: its query and reply, its answer (None: skipped) and its plain label."""

    answered: Answered
    item: int
    answer: object
    label: ItemLabel

    def segment(self, role: Role) -> str:
        return segment_id(self.answered.query.query_id, self.item, role)


def label_tables(answers: Iterable[Answered], obs_ndim: int) -> dict[FeedbackType, pa.Table]:
    """Every type's table (empty where nothing of that type was answered); ``obs_ndim`` is the
    observations' dimensions (descriptions' mean observations have one more)."""
    rows: dict[FeedbackType, list[ItemRow]] = {t: [] for t in FeedbackType}
    for answered in answers:
        labels = item_labels(answered.reply)
        answers_of = answered_items(answered.reply)
        for label in labels:
            rows[answered.query.feedback_type].append(ItemRow(answered, label.item, answers_of[label.item], label))
    return {t: table(t.value, [*_common(rows[t]), *_COLUMNS[t](rows[t], obs_ndim)]) for t in FeedbackType}


def _common(rows: list[ItemRow]) -> list[Column]:
    return [
        Column("query_id", pa.array([r.answered.query.query_id for r in rows], pa.string()), "the query asked"),
        Column("item", pa.array([r.item for r in rows], pa.int64()), "the item's index in its query"),
        Column("answerer", pa.array([r.answered.reply.answerer for r in rows], pa.string()), "who answered"),
        Column(
            "answered_at",
            pa.array([r.answered.answered_at for r in rows], pa.float64()),
            "Unix time (s) the answer was stored",
        ),
        Column(
            "skipped",
            pa.array([r.label.skipped for r in rows], pa.bool_()),
            "the answerer skipped the item (can't tell): its labels are null",
        ),
    ]


def _ids(rows: list[ItemRow], role: Role, present: Callable[[ItemRow], bool] = lambda r: True) -> pa.Array:
    return pa.array([r.segment(role) if present(r) else None for r in rows], pa.string())


def _preference(rows: list[ItemRow]) -> Column:
    values = [None if r.label.preference is None else r.label.preference.value for r in rows]
    return Column("preference", pa.array(values, pa.string()), "first, second or equal (about equally good)")


def _rating(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    return [
        Column("segment_id", _ids(rows, Role.SEGMENT), "the segment rated"),
        Column("rating", pa.array([r.label.rating for r in rows], pa.int64()), "1 (worst) to 10 (best)"),
    ]


def _comparison(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    return [
        Column("first_segment_id", _ids(rows, Role.FIRST), "the pair's first segment"),
        Column("second_segment_id", _ids(rows, Role.SECOND), "the pair's second segment"),
        _preference(rows),
    ]


def _demonstration(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    queries = [_demonstration_query(r) for r in rows]
    return [
        Column("horizon", pa.array([q.horizon for q in queries], pa.int64()), "steps asked for"),
        *start_columns([q.starts[r.item] for q, r in zip(queries, rows, strict=True)]),
        Column(
            "segment_id",
            _ids(rows, Role.DEMONSTRATION, lambda r: isinstance(r.answer, Segment)),
            "the demonstration (null: skipped)",
        ),
        Column(
            "steps",
            pa.array([r.label.steps for r in rows], pa.int64()),
            "its steps (fewer than horizon where the episode ended)",
        ),
    ]


def _demonstration_query(row: ItemRow) -> DemonstrationQuery:
    query = row.answered.query
    assert isinstance(query, DemonstrationQuery)  # the rows of the demonstration table
    return query


def _correction(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    def shown(row: ItemRow) -> bool:
        return isinstance(row.answer, Correction) and row.answer.found

    return [
        Column("segment_id", _ids(rows, Role.SEGMENT), "the segment corrected"),
        Column(
            "found",
            pa.array([r.label.found for r in rows], pa.bool_()),
            "better behaviour was shown (false: the answerer found none better)",
        ),
        Column(
            "correction_segment_id",
            _ids(rows, Role.CORRECTION, shown),
            "the better behaviour, from the same start state (null: none found, or skipped)",
        ),
        Column("steps", pa.array([r.label.steps for r in rows], pa.int64()), "the correction's steps"),
    ]


def _description(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    descriptions = [r.answer if isinstance(r.answer, Description) else None for r in rows]
    return [
        Column("segment_id", _ids(rows, Role.SEGMENT), "the segment whose (observation, action) pairs are described"),
        *description_columns(descriptions, "", obs_ndim),
    ]


def _descriptive_preference(rows: list[ItemRow], obs_ndim: int) -> list[Column]:
    answers = [r.answer if isinstance(r.answer, DescriptivePreference) else None for r in rows]
    return [
        Column("first_segment_id", _ids(rows, Role.FIRST), "the segment naming the first region"),
        Column("second_segment_id", _ids(rows, Role.SECOND), "the segment naming the second region"),
        _preference(rows),
        Column(
            "first_cluster",
            pa.array([None if a is None else a.first_cluster for a in answers], pa.int64()),
            "the cluster of the first description the preference judged (null: it judged the whole regions)",
        ),
        Column(
            "second_cluster",
            pa.array([None if a is None else a.second_cluster for a in answers], pa.int64()),
            "the cluster of the second description the preference judged (null: it judged the whole regions)",
        ),
        *description_columns([None if a is None else a.first for a in answers], "first_", obs_ndim),
        *description_columns([None if a is None else a.second for a in answers], "second_", obs_ndim),
    ]


_COLUMNS: dict[FeedbackType, Callable[[list[ItemRow], int], list[Column]]] = {
    FeedbackType.RATING: _rating,
    FeedbackType.COMPARISON: _comparison,
    FeedbackType.DEMONSTRATION: _demonstration,
    FeedbackType.CORRECTION: _correction,
    FeedbackType.DESCRIPTION: _description,
    FeedbackType.DESCRIPTIVE_PREFERENCE: _descriptive_preference,
}
"""The label columns of each type (after the columns every type has)."""
