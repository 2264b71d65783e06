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
from collections.abc import Callable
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
        level: the survival shift the answers imply for these models (``level.py``), in std; None: not learnt
            (or not yet identified).
    """

    version: int
    net: TypedRewardNet
    encoder: FeatureEncoder
    trained: tuple[FeedbackType, ...]
    gates: tuple[float, ...] | None = None
    level: float | None = None

    def predict(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(B, *obs_shape)``, ``(B, ...)`` -> ``(len(trained), masks, B)`` rewards of the trained types."""
        return self._predict_encoded(self.encoder(observations, actions))

    def predict_raw(self, raw: np.ndarray) -> np.ndarray:
        """``predict`` of raw features ``(B, d)`` (``FeatureEncoder.raw``, as the training items keep them)."""
        return self._predict_encoded(((raw - self.encoder.mean) / self.encoder.std).astype(np.float32))

    def _predict_encoded(self, features: np.ndarray) -> np.ndarray:
        if len(features) <= FEW_ROWS:
            return self.net.predict_few(features)
        with torch.inference_mode():
            return self.net.predict(torch.from_numpy(features)).numpy()


class JointReward:
    """Scores (s, a) pairs with the latest snapshot: ``(B,)`` joint rewards (zeros before any model).

    Args:
        combination: average the standardised types, or weight them by inverse uncertainty.
        shift: added to the combined, standardised reward (``REWARD_SHIFT``).
        learn_shift: add each snapshot's learnt level instead (``level.py``), where the answers identified one
            (``shift`` until then).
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
        learn_shift: bool = False,
    ) -> None:
        if gate_power < 0:
            raise ValueError(f"gate_power must be >= 0, got {gate_power}")
        self.combination = Combination(combination)
        self.shift = float(shift)
        self.gated = gated
        self.gate_power = float(gate_power)
        self.clip = clip
        self.learn_shift = learn_shift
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
        stats = reference_stats(snapshot, reference_observations, reference_actions)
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
        z, variance, weights, _ = self._scored(observations, actions, update)
        return z, variance, weights

    def _scored(
        self, observations: np.ndarray, actions: np.ndarray, update: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, RewardSnapshot | None]:
        started = time.perf_counter()
        with self._lock:
            snapshot, stats = self._snapshot, self._stats
        if update:
            self.lock_wait_s += time.perf_counter() - started
        if snapshot is None or stats is None or not snapshot.trained:
            empty = np.zeros((0, len(observations)))
            return empty, empty, None, snapshot
        rewards = snapshot.predict(observations, actions)  # (T, M, B)
        mean = mean_over(rewards, axis=1)
        if update:
            fold(stats, mean.T)
        return (*self._standardise(snapshot, stats, rewards, mean), snapshot)

    def _standardise(
        self, snapshot: RewardSnapshot, stats: RunningMeanStd, rewards: np.ndarray, mean: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(T, M, B)`` predictions (and their mean over masks, if known) -> standardised means, variances
        and type weights."""
        mean = mean_over(rewards, axis=1) if mean is None else mean
        variance = mean_over(np.square(rewards - mean[:, None]), axis=1)  # np.var's own checks cost 4x on a step
        scale = np.sqrt(stats.var + 1e-8)[:, None]
        gates = self.gates_of(snapshot)
        weights = None if gates is None else gates**self.gate_power
        return (mean - stats.mean[:, None]) / scale, variance / scale**2, weights

    def combined_raw(self, snapshot: RewardSnapshot, stats: RunningMeanStd) -> Callable[[np.ndarray], np.ndarray]:
        """Raw features ``(N, d)`` -> the unshifted joint reward of ``snapshot`` under ``stats`` (neither
        published yet: the level is fitted before the snapshot goes out)."""

        def joint(raw: np.ndarray) -> np.ndarray:
            if not snapshot.trained or not len(raw):
                return np.zeros(len(raw), np.float32)
            z, variance, weights = self._standardise(snapshot, stats, snapshot.predict_raw(raw))
            return combine(z, variance, self.combination, weights)

        return joint

    def gates_of(self, snapshot: RewardSnapshot | None) -> np.ndarray | None:
        """``snapshot``'s type gates ``(T,)`` if this joint reward is gated (None: ungated)."""
        if not self.gated or snapshot is None or snapshot.gates is None:
            return None
        return np.asarray(snapshot.gates, np.float64)

    def __call__(self, observations: np.ndarray, actions: np.ndarray, update: bool = True) -> np.ndarray:
        z, variance, gates, snapshot = self._scored(observations, actions, update)
        combined = combine(z, variance, self.combination, gates)
        return self.shifted(combined, has_model=len(z) > 0, shift=self.shift_of(snapshot))

    @classmethod
    def of(cls, config: LearnerConfig) -> JointReward:
        """The joint reward a run's settings describe."""
        return cls(config.combination, config.reward_shift, config.gate_by_validation, config.gate_power,
                   config.reward_clip, config.learn_shift)  # fmt: skip

    def shift_of(self, snapshot: RewardSnapshot | None) -> float:
        """The shift ``snapshot``'s steps are paid with (``shift_for`` its level)."""
        return self.shift_for(None if snapshot is None else snapshot.level)

    def shift_for(self, level: float | None) -> float:
        """The shift paid with a snapshot of learnt level ``level``: that level when the shift is learnt and
        the answers identified one, else the fixed ``shift`` (where no episode ends by termination the level is
        never fitted, and there the fixed shift, a constant on every step, is what the default pays)."""
        return float(level) if self.learn_shift and level is not None else self.shift

    @property
    def current_shift(self) -> float:
        """The shift of the current snapshot (``shift_of``)."""
        return self.shift_of(self._snapshot)

    def shifted(self, joint: np.ndarray, has_model: bool = True, shift: float | None = None) -> np.ndarray:
        """``max(joint + shift, 0)``, or ``joint + shift`` unclipped (no shift, ``shift = 0``; zeros
        before any model). ``shift`` None: the current snapshot's (``current_shift``)."""
        shift = self.current_shift if shift is None else shift
        if shift == 0.0 or not has_model:
            return joint
        shifted = joint + shift
        return (np.maximum(shifted, 0.0) if self.clip else shifted).astype(np.float32)


def reference_stats(
    snapshot: RewardSnapshot, reference_observations: np.ndarray, reference_actions: np.ndarray
) -> RunningMeanStd:
    """Each trained type's standardisation, started from its predictions on reference pairs."""
    stats = RunningMeanStd(shape=(len(snapshot.trained),))
    if len(reference_observations) and snapshot.trained:
        stats.update(snapshot.predict(reference_observations, reference_actions).mean(axis=1).T)
    return stats


def fold(stats: RunningMeanStd, batch: np.ndarray) -> None:
    """``stats.update(batch)`` (``(B, T)``) with the batch's moments computed directly (the same
    values; SB3's ``np.var`` call was a fifth of a step's scoring time)."""
    mean = mean_over(batch, axis=0)
    stats.update_from_moments(mean, mean_over(np.square(batch - mean), axis=0), len(batch))


def mean_over(values: np.ndarray, axis: int) -> np.ndarray:
    """``values.mean(axis)`` as a sum over the count: ``ndarray.mean``'s own bookkeeping doubles the cost of
    a small mean (10 against 5 us), five of them a step: the agent's per-step scoring takes 0.90x the time
    (``bench/results/scoring.md``)."""
    return np.add.reduce(values, axis=axis) / values.shape[axis]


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
