"""Typed configuration of the labelling server; its command line is generated from it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.settings import option
from ground_truth.config import WorldConfig
from protocol import FeedbackType
from protocol.kinds import feedback_type_names, parse_feedback_types

WORLD_DEFAULTS = {
    "world.state_dir": Path("labelling_state"),
    "world.n_clusters": 50,
    "world.n_workers": 1,
}
"""Where the labelling server's world differs from the oracle's: its own state, few clusters (a
person judges each one shown), one worker (replay checks and rollouts only)."""


@dataclass(frozen=True)
class LabellingConfig:
    """People answering queries in a web page, on the ground-truth world of one environment."""

    world: WorldConfig
    """The environment, its experts (the behaviours people choose among), calibration and clusters."""
    feedback_types: tuple[FeedbackType, ...] = field(
        default=tuple(FeedbackType),
        metadata=option(flag="--types", parse=parse_feedback_types, show=feedback_type_names),
    )
    """Comma-separated feedback types people answer here (others: unsupported_type)."""
    host: str = "127.0.0.1"
    """Address of the web page (loopback by default; any other needs a token)."""
    port: int = 8300
    """Port of the web page."""
    token: str | None = None
    """Access token people log in with (required off loopback)."""
    lease_timeout_s: float = field(default=300.0, metadata=option(flag="--lease-timeout"))
    """Seconds before a task a person took and left unanswered goes back to the board."""
    render_size: int = 240
    """Frame size of clips and drives, in pixels."""
    render_workers: int = 1
    """Processes rendering clips."""
