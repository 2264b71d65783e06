"""Segments and their returns: random behaviour cut with its start snapshots, discounted returns."""

from __future__ import annotations

import numpy as np

from protocol import Segment
from simulation.simulators import make_simulator


def discounted_return(rewards: np.ndarray, gamma: float) -> float:
    """``sum_t gamma^t r_t`` over a segment's rewards ``(T,)``."""
    return float(np.dot(gamma ** np.arange(len(rewards)), rewards))


def random_segments(env_id: str, n: int, length: int, seed: int) -> list[Segment]:
    """``n`` segments of random behaviour, each starting a few steps into its own episode."""
    sim = make_simulator(env_id)
    sim.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    segments: list[Segment] = []
    while len(segments) < n:
        obs = sim.reset(seed=int(rng.integers(2**31)))
        ended = False
        for _ in range(int(rng.integers(0, 20))):
            obs, _, terminated, truncated = sim.step(sim.action_space.sample())
            ended = ended or terminated or truncated
        if ended:  # the episode ended before the segment could start: try another
            continue
        start, observations, actions = sim.snapshot(), [], []
        for _ in range(length):
            action = sim.action_space.sample()
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated = sim.step(action)
            if terminated or truncated:
                break
        segments.append(Segment(observations=np.stack(observations), actions=np.stack(actions), start=start))
    return segments
