"""The calibration set and the rating bins built from it.

The calibration set holds segments of expert checkpoints and random behaviour (random start
indices, truncated at episode ends, as in the paper) with their true per-step rewards, and all
their (state, action, reward) steps, which seed the k-means buffer. Rating bins are 10 equal-width
bins of discounted segment returns; they start from the calibration set and then follow the
segments the oracle is asked about, over a configurable window.
"""

from __future__ import annotations

import json
import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.files import save_npz
from ground_truth.pool import Trajectory

N_BINS = 10


@dataclass(frozen=True)
class CalibrationSet:
    """Segments and steps the oracle calibrates on.

    Attributes:
        segment_rewards: ``(N, L)`` float64 true rewards of N segments, zero after each one's length.
        segment_lengths: ``(N,)`` int64.
        segment_sources: ``(N,)`` int64 index into ``sources``.
        sources: names of the policies the segments came from ("random" or a checkpoint).
        observations: ``(M, *obs_shape)`` float64, every calibration step.
        actions: ``(M, ...)`` actions of those steps.
        rewards: ``(M,)`` float64 true rewards of those steps.
        gamma: the discount of segment returns (the experts' own).
        fingerprint: identifies the experts it was built from.
    """

    segment_rewards: np.ndarray
    segment_lengths: np.ndarray
    segment_sources: np.ndarray
    sources: tuple[str, ...]
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    gamma: float
    fingerprint: str

    def __len__(self) -> int:
        return len(self.segment_lengths)

    def segment_values(self, value: Callable[[np.ndarray], float]) -> np.ndarray:
        """``(N,)`` the value (e.g. discounted return) of each calibration segment."""
        return np.array([value(r[:n]) for r, n in zip(self.segment_rewards, self.segment_lengths, strict=True)])

    def save(self, path: Path) -> None:
        meta = {"sources": list(self.sources), "gamma": self.gamma, "fingerprint": self.fingerprint}
        save_npz(
            path,
            compressed=True,
            segment_rewards=self.segment_rewards,
            segment_lengths=self.segment_lengths,
            segment_sources=self.segment_sources,
            observations=self.observations,
            actions=self.actions,
            rewards=self.rewards,
            meta=np.array(json.dumps(meta)),
        )

    @classmethod
    def load(cls, path: Path) -> CalibrationSet:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            return cls(
                segment_rewards=data["segment_rewards"],
                segment_lengths=data["segment_lengths"],
                segment_sources=data["segment_sources"],
                sources=tuple(meta["sources"]),
                observations=data["observations"],
                actions=data["actions"],
                rewards=data["rewards"],
                gamma=float(meta["gamma"]),
                fingerprint=str(meta["fingerprint"]),
            )


def build_calibration_set(
    trajectories: Sequence[Trajectory],
    *,
    segment_length: int,
    segments_per_source: int,
    gamma: float,
    fingerprint: str,
    seed: int,
) -> CalibrationSet:
    """Cut segments at random start indices from each policy's steps, truncated at episode ends."""
    rng = np.random.default_rng(seed)
    seg_rewards, seg_lengths, seg_sources = [], [], []
    for source_index, trajectory in enumerate(trajectories):
        n = len(trajectory.rewards)
        # Index of the last step of the episode each step belongs to.
        ends = np.flatnonzero(trajectory.episode_ends)
        episode_last = ends[np.searchsorted(ends, np.arange(n))]
        for start in rng.integers(0, n, size=segments_per_source):
            stop = min(start + segment_length, episode_last[start] + 1)
            rewards = np.zeros(segment_length)
            rewards[: stop - start] = trajectory.rewards[start:stop]
            seg_rewards.append(rewards)
            seg_lengths.append(stop - start)
            seg_sources.append(source_index)
    return CalibrationSet(
        segment_rewards=np.stack(seg_rewards),
        segment_lengths=np.asarray(seg_lengths, dtype=np.int64),
        segment_sources=np.asarray(seg_sources, dtype=np.int64),
        sources=tuple(t.source for t in trajectories),
        observations=np.concatenate([t.observations for t in trajectories]),
        actions=np.concatenate([t.actions for t in trajectories]),
        rewards=np.concatenate([t.rewards for t in trajectories]),
        gamma=gamma,
        fingerprint=fingerprint,
    )


@dataclass(frozen=True)
class RatingBins:
    """Ten equal-width bins over ``[low, high]`` of discounted returns; 1 = lowest bin, 10 = highest.

    Attributes:
        edges: ``(11,)`` bin edges.
        std: std of the returns the bins were built from (the scale of "equal" comparisons).
        skip_threshold: the teacher's skip threshold on this distribution, or None.
    """

    edges: np.ndarray
    std: float
    skip_threshold: float | None

    @property
    def low(self) -> float:
        return float(self.edges[0])

    @property
    def high(self) -> float:
        return float(self.edges[-1])

    def rating(self, value: float) -> int:
        """The rating 1-10 of a return; returns outside the range get 1 or 10."""
        return int(np.clip(np.searchsorted(self.edges[1:-1], value, side="right") + 1, 1, N_BINS))


WIDENING = 1.0
"""How fast the rating range may widen: by at most this fraction of its width per ``window`` new
returns, in proportion to how many arrive (see ``ReturnWindow``)."""


class InvalidWindowState(ValueError):
    """A persisted rating window that cannot be what this oracle saved (non-finite, implausible or
    inconsistent values): it is quarantined and the window starts again from the calibration."""


class ReturnWindow:
    """The returns the rating bins follow: the calibration returns, then displaced by the returns of
    the segments the oracle is asked about, ``window`` at most. ``window=0`` keeps the calibration
    bins fixed. Thread-safe.

    The paper (section 3.2, appendix D.1) rates with ten equal-width bins over the range of the
    returns; so do these, over ``[low, high]``, with one guard for a shared, online window: the range
    follows the window's minimum and maximum exactly when they move inward or widen slowly, but
    may widen by at most ``widening x width x n / window`` when ``n`` new returns arrive. On
    ordinary data (returns inside the range, or an agent improving over many queries) the edges are
    the paper's exactly. A few extreme segments cannot stretch the bins: 100 returns of 1e6 in a
    window of 10,000 widen the range by at most 1 % per side (``widening`` 1), where an exact
    maximum would put every ordinary segment in bin 1. The "equal" scale (10 % of the returns'
    std) and the skip threshold are computed on the returns clipped to the range, so they are not
    moved either; on ordinary data that clipping changes nothing.
    """

    def __init__(
        self,
        calibration_returns: np.ndarray,
        window: int,
        skip_threshold: Callable[[np.ndarray], float | None],
        *,
        widening: float = WIDENING,
    ) -> None:
        if len(calibration_returns) < 2:
            raise ValueError("the calibration set needs at least two segments to make rating bins")
        self._fixed = window == 0
        self._window = window
        self._widening = widening
        # Until online returns arrive, `window` of the calibration returns stand in.
        # A seeded random subsample: the returns are ordered by source, so a tail would be biased.
        order = np.random.default_rng(0).permutation(len(calibration_returns))
        initial = calibration_returns if self._fixed else calibration_returns[order[:window]]
        self._returns: deque[float] = deque(initial.tolist(), maxlen=None if self._fixed else window)
        self._low, self._high = float(initial.min()), float(initial.max())
        self._skip_threshold = skip_threshold
        self._lock = threading.Lock()
        self._bins = self._make_bins(self._array())
        self.online_count = 0

    def bins(self) -> RatingBins:
        with self._lock:
            return self._bins

    def add(self, returns: Sequence[float]) -> None:
        """Let the bins follow newly seen segment returns (finite ones: see ``Oracle.observe``)."""
        returns = [r for r in returns if math.isfinite(r)]
        if self._fixed or not returns:
            return
        with self._lock:
            self._returns.extend(returns)
            self.online_count += len(returns)
            values = self._array()  # once per update: the window holds up to 10,000 returns
            self._follow(values, len(returns))
            self._bins = self._make_bins(values)

    def values(self) -> np.ndarray:
        with self._lock:
            return self._array()

    @property
    def range(self) -> tuple[float, float]:
        """The ``[low, high]`` the bins span now."""
        with self._lock:
            return self._low, self._high

    def restore_online(self, returns: np.ndarray, online_count: int, low: float, high: float, largest: float) -> None:
        """Resume from a persisted window (see ``values`` and ``range``).

        Raises:
            InvalidWindowState: the values are not finite, larger in magnitude than ``largest``,
                more than the window holds, or the range is not inside them.
        """
        if self._fixed:
            return
        returns = np.asarray(returns, dtype=np.float64)
        problem = _window_problem(returns, online_count, low, high, largest, self._window)
        if problem:
            raise InvalidWindowState(problem)
        with self._lock:
            self._returns.clear()
            self._returns.extend(returns.tolist())
            self.online_count = int(online_count)
            self._low, self._high = float(low), float(high)
            self._bins = self._make_bins(self._array())

    def _array(self) -> np.ndarray:
        return np.fromiter(self._returns, dtype=np.float64)

    def _follow(self, values: np.ndarray, arrived: int) -> None:
        low, high = float(values.min()), float(values.max())
        step = self._widening * max(self._high - self._low, 1e-6) * arrived / self._window
        new_low, new_high = max(low, self._low - step), min(high, self._high + step)
        if new_low >= new_high:  # every return lies past the allowed range: a window's worth moved at once
            new_low, new_high = low, high
        self._low, self._high = new_low, new_high

    def _make_bins(self, values: np.ndarray) -> RatingBins:
        low, high = self._low, self._high
        values = np.clip(values, low, high)
        if high <= low:
            high = low + 1e-6
        return RatingBins(
            edges=np.linspace(low, high, N_BINS + 1),
            std=float(values.std()),
            skip_threshold=self._skip_threshold(values),
        )


def _window_problem(
    returns: np.ndarray, online_count: object, low: float, high: float, largest: float, window: int
) -> str | None:
    """What is wrong with a persisted window, or None."""
    if returns.ndim != 1 or not 2 <= len(returns) <= window:
        return f"{returns.shape} returns, the window holds 2 to {window}"
    if not np.isfinite(returns).all() or not np.isfinite([low, high]).all():
        return "non-finite returns or range"
    if np.abs(returns).max() > largest:
        return f"a return of {float(np.abs(returns).max()):.3g}, past the plausible {largest:.3g}"
    if not isinstance(online_count, (int, np.integer)) or online_count < 0:
        return f"online count {online_count!r}"
    if not returns.min() <= low <= high <= returns.max():
        return f"range [{low}, {high}] outside the returns' [{returns.min()}, {returns.max()}]"
    return None
