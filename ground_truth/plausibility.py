"""What an environment can plausibly produce, measured on its calibration steps.

Input checks (action bounds, applied forces) refuse what the environment could never produce; this
is the second line, for the shared online state: a replayed segment's steps enter the rating
window and the k-means buffer only if they look like the environment's. A valid but extreme
segment (a start state moving at 1e5 m/s, say, which replays exactly) is still answered, but it
cannot move the bins or the clusters that every other asker is answered from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.limits import MAX_SEGMENT_STEPS

REWARD_MARGIN = 1.0
"""Per-step rewards are plausible within the calibration's range widened by this many times its
span on each side (HalfCheetah-v5's -3..12 per step: -18..27). An agent better than the experts
stays inside; a 1e6 control cost or a 4e6 N push does not."""
OBSERVATION_MARGIN = 10.0
"""Observations are plausible within the calibration's per-feature range widened by this many times
its span (at least 1 in the feature's units) on each side: loose, since agents explore states the
calibration policies never visit."""


@dataclass(frozen=True)
class Plausibility:
    """Bounds on per-step rewards and observation features.

    Attributes:
        reward_low, reward_high: plausible per-step rewards.
        obs_low, obs_high: ``(obs_dim,)`` plausible values of each flattened observation feature.
    """

    reward_low: float
    reward_high: float
    obs_low: np.ndarray
    obs_high: np.ndarray

    @classmethod
    def from_steps(cls, observations: np.ndarray, rewards: np.ndarray) -> Plausibility:
        """Bounds around calibration steps ``observations (M, *obs_shape)`` and ``rewards (M,)``."""
        r_low, r_high = float(rewards.min()), float(rewards.max())
        r_span = max(r_high - r_low, 1.0)
        flat = observations.reshape(len(observations), -1)
        o_low, o_high = flat.min(axis=0), flat.max(axis=0)
        o_span = np.maximum(o_high - o_low, 1.0)
        return cls(
            reward_low=r_low - REWARD_MARGIN * r_span,
            reward_high=r_high + REWARD_MARGIN * r_span,
            obs_low=o_low - OBSERVATION_MARGIN * o_span,
            obs_high=o_high + OBSERVATION_MARGIN * o_span,
        )

    def segment(self, observations: np.ndarray, rewards: np.ndarray) -> bool:
        """Whether every step of a replayed segment is plausible (finite, and inside the bounds)."""
        flat = np.asarray(observations, dtype=np.float64).reshape(len(observations), -1)
        rewards = np.asarray(rewards, dtype=np.float64)
        return bool(
            np.isfinite(rewards).all()
            and np.isfinite(flat).all()
            and ((rewards >= self.reward_low) & (rewards <= self.reward_high)).all()
            and ((flat >= self.obs_low) & (flat <= self.obs_high)).all()
        )

    @property
    def largest_return(self) -> float:
        """No plausible segment's (discounted or not) return is larger in magnitude than this."""
        return MAX_SEGMENT_STEPS * max(abs(self.reward_low), abs(self.reward_high))
