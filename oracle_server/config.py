"""Typed configuration of the oracle, parsed only by the command line (its service's:
``network.answerer.ServiceConfig``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from common.settings import option
from ground_truth.config import WorldConfig
from oracle_server.teacher import TeacherConfig
from protocol import FeedbackType
from protocol.kinds import feedback_type_names, parse_feedback_types


class DescriptivePreferenceVariant(StrEnum):
    """What a descriptive preference compares."""

    REGIONS = "regions"
    """The two segments' regions: the mean over each segment's pairs of their cluster's judged reward."""
    SAMPLED_CLUSTERS = "sampled-clusters"
    """One cluster drawn from each segment's description, named in the reply (the paper's variant)."""


@dataclass(frozen=True)
class OracleConfig:
    """The simulated teacher on top of one environment's ground-truth world."""

    world: WorldConfig
    """The environment, its experts, workers, calibration and clusters."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    """The simulated teacher's noise and irrationalities."""
    feedback_types: tuple[FeedbackType, ...] = field(
        default=tuple(FeedbackType),
        metadata=option(flag="--types", parse=parse_feedback_types, show=feedback_type_names),
    )
    """Comma-separated types it answers; the others get unsupported_type (people may answer them elsewhere)."""
    descriptive_preference: DescriptivePreferenceVariant = DescriptivePreferenceVariant.REGIONS
    """What a descriptive preference compares: the two segments' regions, or one cluster of each
    segment's description drawn at random and named in the reply (sampled-clusters: the paper's
    preferences between randomly sampled clusters). Regions by default: they are what an asker
    chose the pair for, and an asker that trains on regions learns the wrong target from a sampled
    cluster's answer."""
    rating_window: int = 10_000
    """Returns the rating bins follow (calibration first, then queried segments); 0: fixed bins."""
    max_query_steps: int = 100_000
    """Most simulated steps one query may cost (items x steps x policies: a replay is one policy, a
    demonstration one per expert plus random behaviour for the teacher's mistakes, a correction both);
    costlier queries get query_too_costly before any work. 256 comparisons of 50-step pairs cost
    25,600; 100 demonstrations of 1,000 steps from 3 experts, 400,000 (~50 s of both workers)."""

    @property
    def env_id(self) -> str:
        return self.world.env_id
