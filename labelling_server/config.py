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
    """Address of the web page (loopback by default; any other needs --labellers)."""
    port: int = 8300
    """Port of the web page."""
    labellers: Path | None = None
    """TOML file of the people who may log in, each with a password or an invite link; write it with
    `labelling-server labellers add NAME`. Changes count while the server runs. Without it (and without
    --token), anyone reaching the page logs in under any name: allowed on loopback only."""
    token: str | None = None
    """One access token for everybody, who then name themselves (names are not checked; loopback only; not
    with --labellers)."""
    secret_key_file: Path | None = None
    """File holding the key that signs session cookies, made on the first start so that sessions outlive
    restarts (none: session_secret in the environment's state directory)."""
    lease_timeout_s: float = field(default=300.0, metadata=option(flag="--lease-timeout"))
    """Seconds before a task a person took and left unanswered goes back to the board."""
    heartbeat_timeout_s: float = field(default=45.0, metadata=option(flag="--heartbeat-timeout"))
    """Seconds without a heartbeat from the page (it sends one every quarter of this) before its task goes
    back to the board: a closed or crashed browser frees its task this soon."""
    undo_window_s: float = field(default=30.0, metadata=option(flag="--undo-window"))
    """Seconds a person may undo their last answer on the page; a query's reply waits this long after its
    last answer, unless the person answers on (0: no undo, no wait)."""
    render_size: int = 240
    """Frame size of clips and drives, in pixels."""
    render_workers: int = 1
    """Processes rendering clips."""

    def __post_init__(self) -> None:
        for name in ("lease_timeout_s", "heartbeat_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"--{name.removesuffix('_s').replace('_', '-')} is a positive number of seconds")
        if not self.undo_window_s >= 0:
            raise ValueError("--undo-window is 0 (no undo) or a positive number of seconds")
        if self.labellers is not None and self.token is not None:
            raise ValueError("give --labellers (a login per person) or --token (one for all), not both")

    @property
    def session_secret_path(self) -> Path:
        """Where the session key is kept."""
        return self.secret_key_file or self.world.env_state_dir / "session_secret"
