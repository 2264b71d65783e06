"""Recorded segments, shared by both of the learner's processes: the agent's process records them,
the feedback process pools them (candidates for queries and a held-out share) and rolls out the
random behaviour a demonstration is compared with."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from protocol import Segment, SimState
from simulation.simulators import make_simulator, rollout_batch


@dataclass(frozen=True)
class RecordedSegment:
    """A segment the agent produced, with what only the learner's own logging may use.

    Attributes:
        segment: observations, actions and start state, as sent to answerers.
        true_rewards: ``(T,)`` the env's rewards (never sent; for correlation metrics and the
            exported dataset only).
        episode_step: the step within its episode where it starts.
        sequence: its number in the pool (set by ``SegmentPool.add``; -1 before).
        next_observation: ``obs_shape``, the observation after its last action (a trajectory has one
            more observation than actions); None: not recorded.
        terminated: whether its last step ended the episode in a terminal state; None: not recorded.
        truncated: whether its last step hit the episode's time limit; None: not recorded.
    """

    segment: Segment
    true_rewards: np.ndarray
    episode_step: int
    sequence: int = -1
    next_observation: np.ndarray | None = None
    terminated: bool | None = None
    truncated: bool | None = None


class SegmentPool:
    """The most recent segments (candidates for queries) and a held-out share (never queried:
    the learned reward's correlation with the true reward is measured on them).

    Args:
        capacity: candidates kept.
        holdout_every: every n-th recorded segment is held out (0: none).
        holdout_capacity: held-out segments kept.
    """

    def __init__(self, capacity: int = 2000, holdout_every: int = 10, holdout_capacity: int = 200) -> None:
        if capacity < 1 or holdout_capacity < 1 or holdout_every < 0:
            raise ValueError(
                f"a pool needs capacity >= 1, holdout_capacity >= 1 and holdout_every >= 0, "
                f"got {capacity}, {holdout_capacity} and {holdout_every}"
            )
        self.candidates: deque[RecordedSegment] = deque(maxlen=capacity)
        self.held_out: deque[RecordedSegment] = deque(maxlen=holdout_capacity)
        self.holdout_every = holdout_every
        self.recorded = 0
        self._lock = threading.Lock()  # the agent adds; the planner and the trainer read

    def add(self, recorded: RecordedSegment) -> None:
        with self._lock:
            self.recorded += 1
            recorded = replace(recorded, sequence=self.recorded)
            if self.holdout_every and self.recorded % self.holdout_every == 0:
                self.held_out.append(recorded)
            else:
                self.candidates.append(recorded)

    def snapshot(self) -> list[RecordedSegment]:
        """The candidates now, oldest first."""
        with self._lock:
            return list(self.candidates)

    def held_out_snapshot(self) -> list[RecordedSegment]:
        with self._lock:
            return list(self.held_out)

    def recent_pairs(self, n_segments: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """Observations and actions of the latest candidates, stacked (reference behaviour)."""
        latest = self.snapshot()[-n_segments:]
        if not latest:
            return np.zeros((0,)), np.zeros((0,))
        return (
            np.concatenate([r.segment.observations for r in latest]),
            np.concatenate([r.segment.actions for r in latest]),
        )


def random_rollout_from(env_id: str, seed: int = 0) -> Callable[[SimState, int], Segment]:
    """Random behaviour of a given length from a start state, in a simulator of its own (the
    counterpart a demonstration is preferred over). Not thread-safe: one caller (the trainer)."""
    sim = make_simulator(env_id)
    sim.action_space.seed(seed)

    def act(observations: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(sim.action_space.sample()) for _ in observations])

    def rollout(start: SimState, length: int) -> Segment:
        return rollout_batch([sim], [start], length, act)[0].to_segment()

    return rollout
