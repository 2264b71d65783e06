"""Everything a learner run is configured by (the ``learner-client`` options, one to one)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from learner_client.joint_reward import REWARD_SHIFT, Combination
from learner_client.selection import SegmentChoice, TypeChoice
from protocol import FeedbackType


class RewardSource(StrEnum):
    LEARNED = "learned"
    """The joint learned reward (the point of the project)."""
    TRUE = "true"
    """The environment's own reward: the baseline, no feedback asked."""


class ScheduleKind(StrEnum):
    UNIFORM = "uniform"
    """The budget after the initial batch is spread evenly over the run."""
    DECREASING = "decreasing"
    """Front-loaded: the asked count grows with the square root of progress."""


@dataclass(frozen=True)
class FeedbackSchedule:
    """How many feedback items should have been asked after ``step`` environment steps.

    Args:
        budget: items over the whole run.
        total_timesteps: the run's length.
        initial_fraction: share of the budget asked at once, before the first policy update.
        kind: how the rest is spread.

    Raises:
        ValueError: a negative budget, a run of no steps, a fraction outside [0, 1] or an unknown kind.
    """

    budget: int
    total_timesteps: int
    initial_fraction: float = 0.1
    kind: ScheduleKind = ScheduleKind.UNIFORM

    def __post_init__(self) -> None:
        if self.budget < 0 or self.total_timesteps <= 0 or not 0.0 <= self.initial_fraction <= 1.0:
            raise ValueError(
                f"a schedule needs budget >= 0, total_timesteps > 0 and initial_fraction in [0, 1], got {self}"
            )
        # "decreasing" == DECREASING but is not DECREASING: coerce, or a string kind would run uniform
        object.__setattr__(self, "kind", ScheduleKind(self.kind))

    def target(self, step: int) -> int:
        initial = round(self.budget * self.initial_fraction)
        progress = min(max(step / self.total_timesteps, 0.0), 1.0)
        if self.kind is ScheduleKind.DECREASING:
            progress = math.sqrt(progress)
        return min(self.budget, initial + math.floor((self.budget - initial) * progress))


@dataclass(frozen=True)
class LearnerConfig:
    env_id: str = "Walker2d-v5"
    algorithm: str = "ppo"
    total_timesteps: int = 100_000
    seed: int = 0
    run_dir: Path = Path("runs/learner")
    reward: RewardSource = RewardSource.LEARNED
    feedback_types: tuple[FeedbackType, ...] = tuple(FeedbackType)
    budget: int = 1000
    initial_fraction: float = 0.1
    schedule: ScheduleKind = ScheduleKind.UNIFORM
    items_per_query: int = 8
    type_choice: TypeChoice = TypeChoice.UNCERTAINTY
    type_mix: dict[FeedbackType, float] = field(default_factory=dict)
    type_costs: dict[FeedbackType, float] = field(default_factory=dict)
    segment_choice: SegmentChoice = SegmentChoice.DISAGREEMENT
    combination: Combination = Combination.INVERSE_VARIANCE
    gate_by_validation: bool = True
    """Weigh each type also by how well it explains the feedback it did not train on."""
    reward_shift: float = REWARD_SHIFT
    segment_length: int = 50
    n_envs: int = 4
    max_in_flight: int = 8
    """Queries sent but not yet answered, at most (a person should not face a flood)."""
    query_timeout_s: float = 60.0
    share_feedback: bool = False
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    namespace: str = "rlhf"
    reward_hidden: tuple[int, ...] = (128, 128, 128)
    reward_round_s: float = 10.0
    checkpoint_every: int = 50_000
    progress_bar: bool = True

    def schedule_for(self) -> FeedbackSchedule:
        return FeedbackSchedule(self.budget, self.total_timesteps, self.initial_fraction, self.schedule)
