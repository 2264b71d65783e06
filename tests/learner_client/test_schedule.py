"""The feedback schedule: how many items should have been asked after a given number of steps."""

from __future__ import annotations

import itertools
import math

import pytest

from learner_client.config import FeedbackSchedule, LearnerConfig, ScheduleKind


@pytest.mark.parametrize("kind", list(ScheduleKind))
def test_initial_batch_at_step_zero_and_whole_budget_at_the_end(kind: ScheduleKind) -> None:
    schedule = FeedbackSchedule(budget=1000, total_timesteps=50_000, initial_fraction=0.1, kind=kind)
    assert schedule.target(0) == 100
    assert schedule.target(-5) == 100  # before the start: the initial batch, not less
    assert schedule.target(49_999) < 1000
    assert schedule.target(50_000) == 1000
    assert schedule.target(10**9) == 1000  # past the end (a resumed run that trains longer)


@pytest.mark.parametrize("kind", list(ScheduleKind))
@pytest.mark.parametrize(
    ("budget", "total", "fraction"), [(1000, 50_000, 0.1), (7, 3, 0.5), (1, 10, 0.0), (333, 999, 1.0), (0, 10, 0.3)]
)
def test_targets_never_decrease_nor_exceed_the_budget(
    kind: ScheduleKind, budget: int, total: int, fraction: float
) -> None:
    schedule = FeedbackSchedule(budget, total, fraction, kind)
    targets = [schedule.target(step) for step in range(0, total + 2, max(1, total // 500))]
    targets.append(schedule.target(total))
    assert all(0 <= t <= budget for t in targets)
    assert all(a <= b for a, b in itertools.pairwise(targets))
    assert targets[-1] == budget


def test_uniform_spreads_the_rest_evenly() -> None:
    schedule = FeedbackSchedule(budget=1100, total_timesteps=1000, initial_fraction=100 / 1100)
    assert schedule.target(0) == 100
    assert [schedule.target(s) for s in (100, 250, 500, 999)] == [200, 350, 600, 1099]


def test_decreasing_is_front_loaded_with_the_square_root_of_progress() -> None:
    uniform = FeedbackSchedule(1000, 10_000, 0.0, ScheduleKind.UNIFORM)
    decreasing = FeedbackSchedule(1000, 10_000, 0.0, ScheduleKind.DECREASING)
    assert decreasing.target(2_500) == 500  # sqrt(1/4) of the budget
    assert decreasing.target(100) == 100
    for step in range(1, 10_000, 97):
        assert decreasing.target(step) >= uniform.target(step)
        assert decreasing.target(step) == math.floor(1000 * math.sqrt(step / 10_000))
    # ... and so asks less per step later: the second half asks fewer than the first
    assert decreasing.target(10_000) - decreasing.target(5_000) < decreasing.target(5_000) - decreasing.target(0)


def test_a_string_kind_is_the_kind_it_names() -> None:
    """``"decreasing" == DECREASING`` but ``is`` is not: a string kind must not silently run uniform."""
    schedule = FeedbackSchedule(1000, 10_000, 0.0, "decreasing")  # type: ignore[arg-type]
    assert schedule.kind is ScheduleKind.DECREASING
    assert schedule.target(2_500) == 500


@pytest.mark.parametrize(
    "kwargs",
    [
        {"budget": -1},
        {"total_timesteps": 0},
        {"total_timesteps": -100},
        {"initial_fraction": -0.1},
        {"initial_fraction": 1.5},
        {"initial_fraction": float("nan")},
        {"kind": "front_loaded"},
    ],
)
def test_bad_values_are_rejected(kwargs: dict[str, object]) -> None:
    arguments: dict[str, object] = {"budget": 100, "total_timesteps": 1000, **kwargs}
    with pytest.raises(ValueError):
        FeedbackSchedule(**arguments)  # type: ignore[arg-type]


def test_learner_config_builds_its_schedule() -> None:
    config = LearnerConfig(budget=200, total_timesteps=4000, initial_fraction=0.25, schedule=ScheduleKind.DECREASING)
    schedule = config.schedule_for()
    assert schedule == FeedbackSchedule(200, 4000, 0.25, ScheduleKind.DECREASING)
    assert schedule.target(0) == 50 and schedule.target(4000) == 200
