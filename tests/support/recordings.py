"""Builders shared by the oracle_server unit tests: recorded segments, true returns, oracle configs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground_truth.config import WorldConfig
from oracle_server.config import OracleConfig
from oracle_server.teacher import TeacherConfig
from protocol import Segment
from simulation.segments import discounted_return
from simulation.simulators import Simulator, replay
from tests.support import TEST_ENV

ORACLE_RTOL = ORACLE_ATOL = 1e-5
"""The oracle's default replay tolerance (``OracleConfig.replay_rtol`` / ``replay_atol``)."""


@dataclass(frozen=True)
class Recording:
    """A segment recorded in a simulator, as a learner would record it, with what the env returned.

    Attributes:
        segment: observations ``(T, *obs_shape)``, actions ``(T, act_dim)`` and the start snapshot.
        rewards: ``(T,)`` the env's rewards of those steps.
        next_observation: the observation after the last step.
        ended: whether the last step terminated or truncated the episode.
    """

    segment: Segment
    rewards: np.ndarray
    next_observation: np.ndarray
    ended: bool


def record(sim: Simulator, *, seed: int, warmup: int, length: int) -> Recording:
    """Reset with ``seed``, take ``warmup`` random steps, snapshot, then record up to ``length`` random
    steps (fewer if the episode ends)."""
    sim.action_space.seed(seed)
    obs = sim.reset(seed=seed)
    for _ in range(warmup):
        obs, _, terminated, truncated = sim.step(sim.action_space.sample())
        assert not (terminated or truncated), "warm-up ended the episode: pick another seed"
    start = sim.snapshot()
    observations, actions, rewards = [], [], []
    ended = False
    for _ in range(length):
        action = sim.action_space.sample()
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated = sim.step(action)
        rewards.append(reward)
        if terminated or truncated:
            ended = True
            break
    segment = Segment(observations=np.stack(observations), actions=np.stack(actions), start=start)
    return Recording(segment, np.asarray(rewards, dtype=np.float64), obs, ended)


def scramble(sim: Simulator, seed: int, steps: int = 7) -> None:
    """Put a simulator somewhere else (another episode, a few steps in), so a restore has work to do."""
    sim.action_space.seed(seed)
    sim.reset(seed=seed)
    for _ in range(steps):
        _, _, terminated, truncated = sim.step(sim.action_space.sample())
        if terminated or truncated:
            sim.reset(seed=seed + 1)


def true_return(sim: Simulator, segment: Segment, gamma: float, *, exact: bool = False) -> float:
    """The discounted return of a segment, replayed in ``sim`` (bit-exact check when ``exact``)."""
    tol = 0.0 if exact else ORACLE_RTOL
    return discounted_return(replay(sim, segment, rtol=tol, atol=tol), gamma)


def with_observations(segment: Segment, observations: np.ndarray) -> Segment:
    return Segment(observations=observations, actions=segment.actions, start=segment.start)


def truncated(segment: Segment, length: int) -> Segment:
    return Segment(observations=segment.observations[:length], actions=segment.actions[:length], start=segment.start)


def oracle_config(
    state_dir: Path,
    expert_dir: Path | None,
    *,
    teacher: TeacherConfig | None = None,
    n_workers: int = 0,
    rating_window: int = 10_000,
) -> OracleConfig:
    """The small, fast oracle configuration of these tests."""
    world = WorldConfig(env_id=TEST_ENV, expert_dir=expert_dir, state_dir=state_dir, n_workers=n_workers,
                        n_clusters=50, calibration_steps=500, calibration_segments=20)  # fmt: skip
    return OracleConfig(world, teacher=teacher or TeacherConfig(), rating_window=rating_window)


def with_world(config: OracleConfig, **changes: object) -> OracleConfig:
    """``config`` with some of its world's settings changed."""
    return dataclasses.replace(config, world=dataclasses.replace(config.world, **changes))  # type: ignore[arg-type]
