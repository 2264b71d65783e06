"""The joint reward: every trained type's prediction, standardised, then combined.

Each type's reward model has its own scale (ratings regress onto [-1, 1], Bradley-Terry utilities
are unbounded, descriptions are in the env's reward units), so its mean prediction over masks is
standardised by a running mean/std of that type (vectorised over the batch and the types, SB3's
``RunningMeanStd``). The types are then averaged, or weighted by inverse uncertainty: the variance
over a type's own masks, divided by that type's running variance so that it is on the same
standardised scale as the prediction it qualifies. (The authors' code divided by a std across
*different* models per sample, which reduces to a plain sum.)
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
from stable_baselines3.common.running_mean_std import RunningMeanStd

from learner_client.config import REWARD_SHIFT, Combination, LearnerConfig
from learner_client.reward.model import FeatureEncoder, TypedRewardNet
from protocol import FeedbackType

FEW_ROWS = 4
"""Batches up to this size (the agent's step: one row per env, 4 envs in the HalfCheetah and
Walker2d recipes) are scored in numpy, larger ones in torch. With the other core busy (two cells side
by side) numpy's OpenBLAS threads contend: the every-unit path took 6-32 ms a call at 8-64 rows, and
the mask-sliced one 67 ms at 256 rows against torch's 10 (``bench/results/scoring.md``)."""

VARIANCE_FLOOR = 1e-3
"""Smallest standardised variance a type is weighted by: keeps one overconfident model from taking
all the weight."""


@dataclass(frozen=True)
class RewardSnapshot:
    """A published, read-only copy of the reward models (the trainer keeps training its own).

    Attributes:
        version: increases with every publication.
        net: the models, in eval mode.
        encoder: feature standardisation the models were trained with.
        trained: the types that have a trained model, in the order of ``net``'s stack.
        gates: each trained type's weight in the joint reward, from its validation quality
            (``validation.gates``); None weighs all types alike.
    """

    version: int
    net: TypedRewardNet
    encoder: FeatureEncoder
    trained: tuple[FeedbackType, ...]
    gates: tuple[float, ...] | None = None

    def predict(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(B, *obs_shape)``, ``(B, ...)`` -> ``(len(trained), masks, B)`` rewards of the trained types."""
        features = self.encoder(observations, actions)
        if len(features) <= FEW_ROWS:
            return self.net.predict_few(features)
        with torch.inference_mode():
            return self.net.predict(torch.from_numpy(features)).numpy()


class JointReward:
    """Scores (s, a) pairs with the latest snapshot: ``(B,)`` joint rewards (zeros before any model).

    Args:
        combination: average the standardised types, or weight them by inverse uncertainty.
        shift: added to the combined, standardised reward (``REWARD_SHIFT``).
        clip: clip the shifted reward at 0 (no step pays less than ending the episode).
        gated: weigh each type also by its snapshot's validation gate (``validation.py``).
        gate_power: the gates are raised to this power in the combination (not in the type
            choice): 1 weighs a type by its gate; higher powers give the best-validated types
            most of the say (``diagnosis.md``, H7).

    Raises:
        ValueError: a negative ``gate_power``.
    """

    def __init__(
        self,
        combination: Combination | str = Combination.MEAN,
        shift: float = REWARD_SHIFT,
        gated: bool = True,
        gate_power: float = 1.0,
        clip: bool = True,
    ) -> None:
        if gate_power < 0:
            raise ValueError(f"gate_power must be >= 0, got {gate_power}")
        self.combination = Combination(combination)
        self.shift = float(shift)
        self.gated = gated
        self.gate_power = float(gate_power)
        self.clip = clip
        self._snapshot: RewardSnapshot | None = None
        self._stats: RunningMeanStd | None = None
        self._lock = threading.Lock()
        self.lock_wait_s = 0.0
        """Time the scoring path waited for the lock (a publication swapping models in)."""

    @property
    def snapshot(self) -> RewardSnapshot | None:
        return self._snapshot

    @property
    def version(self) -> int:
        return self._snapshot.version if self._snapshot is not None else 0

    def publish(
        self, snapshot: RewardSnapshot, reference_observations: np.ndarray, reference_actions: np.ndarray
    ) -> None:
        """Swap in ``snapshot``, with the standardisation started from its predictions on reference
        pairs (recent agent behaviour), so no step is scored on another model's scale."""
        stats = RunningMeanStd(shape=(len(snapshot.trained),))
        if len(reference_observations) and snapshot.trained:
            stats.update(snapshot.predict(reference_observations, reference_actions).mean(axis=1).T)
        with self._lock:
            self._snapshot, self._stats = snapshot, stats

    def publish_with_stats(self, snapshot: RewardSnapshot, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        """Swap in ``snapshot`` with its standardisation started from given statistics (computed
        where the model was trained).

        Raises:
            ValueError: ``mean`` or ``var`` is not one value per trained type (it would broadcast).
        """
        stats = RunningMeanStd(shape=(len(snapshot.trained),))
        mean, var = np.array(mean, np.float64), np.array(var, np.float64)
        if mean.shape != stats.mean.shape or var.shape != stats.var.shape:
            raise ValueError(
                f"statistics for {len(snapshot.trained)} trained types need shape {stats.mean.shape}, "
                f"got mean {mean.shape} and var {var.shape}"
            )
        stats.mean, stats.var, stats.count = mean, var, float(count)
        with self._lock:
            self._snapshot, self._stats = snapshot, stats

    def stats(self) -> RunningMeanStd | None:
        """The running statistics of the current snapshot's types."""
        with self._lock:
            return self._stats

    def scale(self) -> np.ndarray | None:
        """Each trained type's running std, ``(T,)`` (None before any model)."""
        with self._lock:
            stats = self._stats
        return None if stats is None else np.sqrt(stats.var + 1e-8)

    def standardised(
        self, observations: np.ndarray, actions: np.ndarray, update: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per trained type, the standardised mean prediction and the standardised variance over its
        masks, each ``(len(trained), B)``; ``update`` folds the batch into the running stats."""
        z, variance, _ = self.scored(observations, actions, update)
        return z, variance

    def scored(
        self, observations: np.ndarray, actions: np.ndarray, update: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``standardised``'s two arrays and the type weights ``(T,)`` to combine them with (the gates
        to ``gate_power``; None: ungated), all of one snapshot (a publication may swap models between
        two calls)."""
        started = time.perf_counter()
        with self._lock:
            snapshot, stats = self._snapshot, self._stats
        if update:
            self.lock_wait_s += time.perf_counter() - started
        if snapshot is None or stats is None or not snapshot.trained:
            empty = np.zeros((0, len(observations)))
            return empty, empty, None
        rewards = snapshot.predict(observations, actions)  # (T, M, B)
        mean = rewards.mean(axis=1)
        variance = np.square(rewards - mean[:, None]).mean(axis=1)  # np.var's own checks cost 4x on a step
        if update:
            fold(stats, mean.T)
        scale = np.sqrt(stats.var + 1e-8)[:, None]
        gates = self.gates_of(snapshot)
        weights = None if gates is None else gates**self.gate_power
        return (mean - stats.mean[:, None]) / scale, variance / scale**2, weights

    def gates_of(self, snapshot: RewardSnapshot | None) -> np.ndarray | None:
        """``snapshot``'s type gates ``(T,)`` if this joint reward is gated (None: ungated)."""
        if not self.gated or snapshot is None or snapshot.gates is None:
            return None
        return np.asarray(snapshot.gates, np.float64)

    def __call__(self, observations: np.ndarray, actions: np.ndarray, update: bool = True) -> np.ndarray:
        z, variance, gates = self.scored(observations, actions, update)
        return self.shifted(combine(z, variance, self.combination, gates), has_model=len(z) > 0)

    @classmethod
    def of(cls, config: LearnerConfig) -> JointReward:
        """The joint reward a run's settings describe."""
        return cls(config.combination, config.reward_shift, config.gate_by_validation, config.gate_power,
                   config.reward_clip)  # fmt: skip

    def shifted(self, joint: np.ndarray, has_model: bool = True) -> np.ndarray:
        """``max(joint + shift, 0)``, or ``joint + shift`` unclipped (no shift, ``shift = 0``; zeros
        before any model)."""
        if self.shift == 0.0 or not has_model:
            return joint
        shifted = joint + self.shift
        return (np.maximum(shifted, 0.0) if self.clip else shifted).astype(np.float32)


def fold(stats: RunningMeanStd, batch: np.ndarray) -> None:
    """``stats.update(batch)`` (``(B, T)``) with the batch's moments computed directly (the same
    values; SB3's ``np.var`` call was a fifth of a step's scoring time)."""
    mean = batch.mean(axis=0)
    stats.update_from_moments(mean, np.square(batch - mean).mean(axis=0), len(batch))


def combine(
    z: np.ndarray, variance: np.ndarray, combination: Combination | str, gates: np.ndarray | None = None
) -> np.ndarray:
    """Joint reward ``(B,)`` from standardised predictions and variances ``(T, B)`` (zeros for T = 0),
    each type also weighted by its gate ``(T,)`` when given (a gate of 0 leaves the type out)."""
    if len(z) == 0:
        return np.zeros(z.shape[1], dtype=np.float32)
    type_weights = np.ones((len(z), 1)) if gates is None else np.asarray(gates, np.float64).reshape(-1, 1)
    if Combination(combination) is Combination.MEAN:  # "mean" == MEAN but is not MEAN: coerce, never fall through
        weights = np.broadcast_to(type_weights, z.shape)
    else:
        weights = type_weights / np.maximum(variance, VARIANCE_FLOOR)
    return ((weights * z).sum(axis=0) / weights.sum(axis=0)).astype(np.float32)
