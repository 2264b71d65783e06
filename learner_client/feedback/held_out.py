"""What the feedback process measures the learned reward by: its correlation with the true reward
on held-out segments (recorded, never queried)."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from learner_client.reward.joint import JointReward, combine
from learner_client.segments import RecordedSegment


def held_out_correlations(joint_reward: JointReward, held_out: list[RecordedSegment]) -> dict[str, float]:
    """Pearson correlation of the learned reward with the true reward on held-out segments: per
    step (``step``), per segment return (``segment``), and per step for each type's own model."""
    if joint_reward.snapshot is None or len(held_out) < 3:
        return {}
    trained = joint_reward.snapshot.trained
    observations = np.concatenate([s.segment.observations for s in held_out])
    actions = np.concatenate([s.segment.actions for s in held_out])
    true = np.concatenate([s.true_rewards for s in held_out])
    z, variance, gates = joint_reward.scored(observations, actions, update=False)
    joint = joint_reward.shifted(combine(z, variance, joint_reward.combination, gates))
    starts = np.cumsum([0, *(len(s.segment) for s in held_out)])[:-1]
    result = {
        "step": _pearson(joint, true),
        "segment": _pearson(np.add.reduceat(joint, starts), np.add.reduceat(true, starts)),
    }
    for row, feedback_type in enumerate(trained[: len(z)]):
        result[feedback_type.value] = _pearson(z[row], true)
    return result


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 2 or a.std() < 1e-12 or b.std() < 1e-12:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


class HeldOutEvaluation:
    """The learned reward's correlation with the true reward, recomputed (in the trainer's thread)
    after each publication on the latest ``n`` held-out segments."""

    def __init__(self, joint_reward: JointReward, held_out: Callable[[], list[RecordedSegment]], n: int = 100) -> None:
        self.joint_reward, self.held_out, self.n = joint_reward, held_out, n
        self.latest: dict[str, float] = {}
        self._lock = threading.Lock()

    def __call__(self) -> None:
        result = held_out_correlations(self.joint_reward, self.held_out()[-self.n :])
        with self._lock:
            self.latest = result
