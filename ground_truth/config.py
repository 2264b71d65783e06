"""What the ground truth of one environment is built from: experts, workers, calibration, clusters."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from common.settings import option
from experts import SHIPPED_EXPERT_DIR
from simulation.registry import spec_of


def _default_workers() -> int:
    return min(2, os.cpu_count() or 1)


@dataclass(frozen=True)
class WorldConfig:
    """The ground-truth world of one environment, shared by every answerer (oracle or people)."""

    env_id: str = field(metadata=option(flag="--env"))
    """Environment it answers for, e.g. Walker2d-v5."""
    expert_dir: Path | None = SHIPPED_EXPERT_DIR
    """Directory with <env>/*.policy.npz (or SB3 *.zip) experts and their checkpoints (default: the
    ones shipped in the package; none, or --no-experts: no experts)."""
    state_dir: Path = Path("oracle_state")
    """Where calibration and clusters persist (per environment below it), beside the answerer's own state."""
    n_workers: int = field(default_factory=_default_workers, metadata=option(flag="--workers"))
    """Worker processes stepping simulators and experts (0: inline, in the serving process)."""
    blas_threads: int | None = 1
    """Threads of numpy's BLAS in the process holding the world, set process-wide once it is built
    (calibration runs before, with the default threads; OpenMP's limit applies to the creating
    thread only). Its numpy work on the query path is small (assigning a segment's pairs to k-means
    centres), and OpenBLAS's threads spin for a while after each call, on the cores the simulation
    workers need: with the default 2 threads, description answers took 11-23 ms instead of 6-7 ms
    in phases of the latency bench. None leaves the process's setting alone (for a world embedded
    in a process that needs its threads)."""
    segment_length: int = 50
    """Length of calibration segments (the paper's maximum segment length)."""
    calibration_steps: int = 2000
    """Steps collected from each calibration policy (every checkpoint, every expert, random)."""
    calibration_segments: int = 100
    """Segments cut from each calibration policy's steps."""
    n_clusters: int = field(default=1000, metadata=option(flag="--clusters"))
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
    seed: int = field(default=0, metadata=option(flag="--calibration-seed"))
    """Seed of calibration rollouts, segment cutting and k-means."""

    def __post_init__(self) -> None:
        spec_of(self.env_id)  # an unknown id fails here, in one line, before any worker starts

    @property
    def env_state_dir(self) -> Path:
        return self.state_dir / self.env_id
