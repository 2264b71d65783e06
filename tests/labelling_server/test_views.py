"""The labelling server's views: one per feedback type, each checking what the page sends."""

from __future__ import annotations

import pytest

from labelling_server.board import BoardError, Task
from labelling_server.views import VIEWS
from protocol import FeedbackType


def test_every_feedback_type_has_a_view() -> None:
    assert set(VIEWS) == set(FeedbackType)


def _task(feedback_type: FeedbackType, view: dict[str, object]) -> Task:
    return Task("t-1", feedback_type, "q-1", [view], [{}])


@pytest.mark.parametrize(
    ("feedback_type", "view", "good", "bad"),
    [
        (FeedbackType.RATING, {}, 7, [0, 11, 3.5, True, "7"]),
        (FeedbackType.COMPARISON, {}, "equal", ["both", 1, 1.5]),
        (FeedbackType.DESCRIPTIVE_PREFERENCE, {}, "first", ["left"]),
        (FeedbackType.DESCRIPTION, {"clusters": [{"cluster_id": 3}]}, {"scores": {"3": 10}},
         [{"scores": {"3": 11}}, {"scores": {"4": 5}}, {"scores": {}}, [3]]),
        (FeedbackType.DEMONSTRATION, {"candidates": [{}, {}]}, {"choice": 1}, [{"choice": 2}, {"none": True}, 1]),
        (FeedbackType.CORRECTION, {"candidates": [{}, {}]}, {"none": True}, [{"choice": -1}, {"choice": True}]),
    ],
)  # fmt: skip
def test_a_view_takes_a_well_formed_answer_and_refuses_the_rest(
    feedback_type: FeedbackType, view: dict[str, object], good: object, bad: list[object]
) -> None:
    task = _task(feedback_type, view)
    checked = VIEWS[feedback_type].check(None, task, 0, good)  # type: ignore[arg-type]  (no desk needed here)
    assert checked == good
    for value in bad:
        with pytest.raises(BoardError):
            VIEWS[feedback_type].check(None, task, 0, value)  # type: ignore[arg-type]
