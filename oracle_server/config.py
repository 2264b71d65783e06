"""Typed configuration of the oracle and its service, parsed only by the command line."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from oracle_server.teacher import TeacherConfig
from protocol import DEFAULT_NAMESPACE, FeedbackType


@dataclass(frozen=True)
class OracleConfig:
    """What the oracle knows and how it calibrates."""

    env_id: str
    """Environment it answers for, e.g. ``Walker2d-v5``."""
    expert_dir: Path | None = None
    """Directory with ``<env_id>/*.zip`` expert checkpoints (None: no experts)."""
    state_dir: Path = Path("oracle_state")
    """Where calibration, rating window and clusters persist (per environment below it)."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    """The simulated teacher's noise and irrationalities."""
    feedback_types: tuple[FeedbackType, ...] = tuple(FeedbackType)
    """The types it answers; the others get ``unsupported_type`` (people may answer them elsewhere)."""
    n_workers: int = 2
    """Worker processes stepping simulators and experts (0: inline, in the serving process)."""
    blas_threads: int | None = 1
    """Threads of numpy's BLAS in the process holding the oracle, set process-wide once it is built
    (calibration runs before, with the default threads; OpenMP's limit applies to the creating
    thread only). Its numpy work on the query path is small (assigning a segment's pairs to k-means
    centres), and OpenBLAS's threads spin for a while after each call, on the cores the simulation
    workers need: with the default 2 threads, description answers took 11-23 ms instead of 6-7 ms
    in phases of the latency bench. None leaves the process's setting alone (for an oracle embedded
    in a process that needs its threads)."""
    segment_length: int = 50
    """Length of calibration segments (the paper's maximum segment length)."""
    calibration_steps: int = 2000
    """Steps collected from each calibration policy (every checkpoint, every expert, random)."""
    calibration_segments: int = 100
    """Segments cut from each calibration policy's steps."""
    rating_window: int = 10_000
    """Returns the rating bins follow (calibration first, then queried segments); 0: fixed bins."""
    n_clusters: int = 1000
    """k of the k-means over (state, action) pairs."""
    cluster_buffer: int = 200_000
    """Most (state, action) pairs kept for clustering (reservoir-sampled beyond)."""
    refit_every: int = 20_000
    """New pairs between full background re-fits of the clusters."""
    replay_rtol: float = 1e-5
    """Relative tolerance of the observation check when replaying a segment."""
    replay_atol: float = 1e-5
    """Absolute tolerance of the observation check when replaying a segment."""
    default_gamma: float = 0.99
    """Discount of segment returns when no expert (and so no expert gamma) is loaded."""
    seed: int = 0
    """Seed of calibration rollouts, segment cutting and k-means."""

    @property
    def env_state_dir(self) -> Path:
        return self.state_dir / self.env_id


@dataclass(frozen=True)
class ServiceConfig:
    """How the oracle joins the Zenoh network."""

    answerer_id: str
    """This process's id: the last chunk of its keys and the ``answerer`` of its replies."""
    namespace: str = DEFAULT_NAMESPACE
    """Prefix of every key (separates deployments on one network)."""
    mode: str = "peer"
    """Zenoh mode: ``peer``, ``client`` (of a router) or ``router``."""
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Endpoints to listen on (loopback by default)."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (e.g. a router)."""
    max_pending: int = 64
    """Queries queued or in progress before new ones are answered ``overloaded``."""
    n_threads: int = 8
    """Threads that answer queries (they wait on the worker processes, so more than the cores)."""
    status_period_s: float = 30.0
    """How often the rating window and clusters are persisted."""
    switch_interval_s: float = 0.001
    """The interpreter's thread switch interval while serving (``sys.setswitchinterval``; Python's
    default is 0.005). A thread that needs the interpreter while another computes (a k-means
    update, a publication) waits up to this long for it; 1 ms keeps that wait below a Zenoh round
    trip."""
