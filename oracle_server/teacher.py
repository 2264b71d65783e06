"""The simulated teacher: the paper's noise model plus B-Pref's irrationalities.

Noise (paper, section 3.3 and appendix D.2), one ``beta`` for every type, truncated Gaussians:

- ratings: ``rating + N_T(0, beta * 10)`` truncated to ``[1, 10]``, rounded;
- segment returns (comparisons, corrections): ``sigma = beta * |max - min|`` of the return window,
  truncated to that range; preferences follow the perturbed values, so near-ties flip most;
- cluster rewards (descriptions, descriptive preferences): ``sigma = beta * |max - min|`` of the
  cluster rewards, truncated to that range;
- demonstrations: per feature ``sigma = beta * std`` of the calibration states and actions,
  truncated to the calibration range (states) and the action bounds.

B-Pref (Lee et al., 2021) irrationalities, optional, for all six types:

- ``rationality``: Boltzmann-rational pairwise choices, ``P(first) = sigmoid(rationality * dv / std)``
  with ``dv`` the value difference and ``std`` the return std (``None``: perfectly rational);
- ``myopia``: segment values weight step ``t`` of ``T`` by ``myopia^(T-1-t)`` (later steps count more);
- ``mistake_prob``: the answer is a random one (random rating, flipped preference, random cluster
  reward, random behaviour as demonstration or correction);
- ``skip_quantile``: items whose value (the better one, for pairs) lies below this quantile of the
  value distribution are skipped ("can't tell"): ratings, comparisons, descriptions and
  descriptive preferences. Demonstrations and corrections are never skipped (bad behaviour is what
  a correction is for).

Every random draw comes from a generator seeded by ``(teacher seed, query id)``, so the same query
gets the same noise whatever the order or concurrency of queries.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from common.settings import option
from protocol import Preference


@dataclass(frozen=True)
class TeacherConfig:
    """How the simulated teacher errs."""

    beta: float = 0.0
    """Noise scale of the paper (0: no noise)."""
    seed: int = field(default=0, metadata=option(flag="--teacher-seed"))
    """Teacher seed: with the query id, it fixes every random draw."""
    equal_fraction: float = 0.1
    """Pairs whose values differ by less than this fraction of the value std are "equal"."""
    tie_window: int = 0
    """Which std "equal" comparisons are measured against: 0, the rating window's (calibration, then
    queried segments); N, that of the last N segments compared, this query's included, clipped to
    the rating range. The authors' generator takes 10 % of the std of the segments it pairs; online
    those are one agent's, far narrower than the calibration's experts of every quality."""
    rationality: float | None = None
    """B-Pref's Boltzmann rationality of pairwise choices (none: perfectly rational)."""
    myopia: float = 1.0
    """B-Pref's per-step weight decay towards the segment's start (1: not myopic)."""
    mistake_prob: float = 0.0
    """B-Pref's probability that an item gets a random answer."""
    skip_quantile: float = 0.0
    """B-Pref: items valued below this quantile are skipped (0: never skip)."""

    def __post_init__(self) -> None:
        if not (self.beta >= 0 and np.isfinite(self.beta)):
            raise ValueError(f"beta must be finite and >= 0, got {self.beta}")
        if not 0 <= self.equal_fraction < 1:
            raise ValueError(f"equal_fraction must be in [0, 1), got {self.equal_fraction}")
        if self.tie_window < 0:
            raise ValueError(f"tie_window must be >= 0 (0: the rating window's std), got {self.tie_window}")
        if self.rationality is not None and not self.rationality > 0:
            raise ValueError(
                f"rationality must be > 0 (or None for a perfectly rational teacher), got {self.rationality}"
            )
        if not 0 < self.myopia <= 1:
            raise ValueError(f"myopia must be in (0, 1], got {self.myopia}")
        if not 0 <= self.mistake_prob <= 1:
            raise ValueError(f"mistake_prob must be in [0, 1], got {self.mistake_prob}")
        if not 0 <= self.skip_quantile < 1:
            raise ValueError(f"skip_quantile must be in [0, 1), got {self.skip_quantile}")


def truncated_normal(
    mean: np.ndarray,
    sigma: np.ndarray | float,
    low: np.ndarray | float,
    high: np.ndarray | float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Samples of ``N(mean, sigma)`` truncated to ``[low, high]`` (elementwise, broadcast).

    Where ``sigma`` is 0 the mean is returned unchanged; bounds are widened to include the mean.
    """
    mean = np.asarray(mean, dtype=np.float64)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), mean.shape)
    low = np.minimum(np.broadcast_to(np.asarray(low, dtype=np.float64), mean.shape), mean)
    high = np.maximum(np.broadcast_to(np.asarray(high, dtype=np.float64), mean.shape), mean)
    low, high = np.asarray(low), np.asarray(high)
    out = mean.copy()
    noisy = (sigma > 0) & (high > low)
    if noisy.any():
        m, s = mean[noisy], sigma[noisy]
        from scipy.stats import truncnorm  # 1.8 s to import: not on the path of --help or a bad option

        out[noisy] = truncnorm.rvs((low[noisy] - m) / s, (high[noisy] - m) / s, loc=m, scale=s, random_state=rng)
    return out


class Teacher:
    """Turns true values into the answers of an (optionally noisy, irrational) person."""

    def __init__(self, config: TeacherConfig, gamma: float) -> None:
        self.config = config
        self.gamma = gamma

    def rng(self, query_id: str) -> np.random.Generator:
        """The generator of one query: a function of the teacher seed and the query id only."""
        digest = hashlib.blake2b(query_id.encode(), digest_size=8).digest()
        return np.random.default_rng([self.config.seed, int.from_bytes(digest, "little")])

    def segment_value(self, rewards: np.ndarray) -> float:
        """The discounted return ``sum_t gamma^t r_t`` (with the experts' gamma), myopically weighted."""
        t = np.arange(len(rewards))
        weights = self.gamma**t * self.config.myopia ** (len(rewards) - 1 - t)
        return float(np.dot(weights, rewards))

    def perturb(self, values: np.ndarray, low: float, high: float, rng: np.random.Generator) -> np.ndarray:
        """The paper's value noise: ``N_T(v, beta * |high - low|)`` on ``[low, high]``."""
        if self.config.beta == 0:
            return np.asarray(values, dtype=np.float64)
        return truncated_normal(values, self.config.beta * abs(high - low), low, high, rng)

    def rating(self, rating: int, rng: np.random.Generator) -> int:
        """A rating 1-10 as the person gives it: noisy per the paper, random on a mistake."""
        if self.mistake(rng):
            return int(rng.integers(1, 11))
        if self.config.beta == 0:
            return rating
        noisy = truncated_normal(np.array([float(rating)]), self.config.beta * 10, 1.0, 10.0, rng)[0]
        return int(np.clip(np.rint(noisy), 1, 10))

    def prefer(self, first: float, second: float, scale: float, rng: np.random.Generator) -> Preference:
        """Pairwise choice between two (already perturbed) values.

        Args:
            scale: the std of the values' distribution; differences below ``equal_fraction * scale``
                are "equal", and Boltzmann choices are made on differences in units of it.
        """
        difference = first - second
        if difference == 0 or abs(difference) < self.config.equal_fraction * scale:
            return Preference.EQUAL
        if self.config.rationality is not None:
            p_first = 1.0 / (1.0 + np.exp(-self.config.rationality * difference / max(scale, 1e-12)))
            choice = Preference.FIRST if rng.random() < p_first else Preference.SECOND
        else:
            choice = Preference.FIRST if difference > 0 else Preference.SECOND
        if self.mistake(rng):
            choice = Preference.SECOND if choice is Preference.FIRST else Preference.FIRST
        return choice

    def improves(self, candidate: float, original: float, scale: float) -> bool:
        """Whether a correction's (perturbed) value beats the original's: by at least
        ``equal_fraction * scale``, the margin below which a comparison of the two says "equal".
        Without the margin, ties were decided by floating-point noise: an expert's own behaviour
        came back as a "correction" of itself, better by 2e-5 on a return std of ~90."""
        return candidate - original >= max(self.config.equal_fraction * scale, 0.0) and candidate > original

    def skip(self, value: float, threshold: float | None) -> bool:
        return threshold is not None and value < threshold

    def skip_threshold(self, values: np.ndarray) -> float | None:
        """The value below which items are skipped, from a distribution of values."""
        if self.config.skip_quantile == 0 or len(values) == 0:
            return None
        return float(np.quantile(values, self.config.skip_quantile))

    def perturb_demonstration(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        obs_std: np.ndarray,
        obs_bounds: tuple[np.ndarray, np.ndarray],
        act_std: np.ndarray | None,
        act_bounds: tuple[np.ndarray, np.ndarray] | None,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The paper's demonstration noise on states and (continuous) actions."""
        if self.config.beta == 0:
            return observations, actions
        beta = self.config.beta
        noisy_obs = truncated_normal(observations, beta * obs_std, obs_bounds[0], obs_bounds[1], rng)
        noisy_actions = actions
        if act_std is not None and act_bounds is not None:
            noisy_actions = truncated_normal(actions, beta * act_std, act_bounds[0], act_bounds[1], rng)
            noisy_actions = noisy_actions.astype(actions.dtype)
        return noisy_obs, noisy_actions

    def mistake(self, rng: np.random.Generator) -> bool:
        """Whether this item gets a random answer."""
        return self.config.mistake_prob > 0 and bool(rng.random() < self.config.mistake_prob)


class ComparedValues:
    """The values of the last ``window`` segments compared, whose std is the scale of "equal"
    comparisons when ``TeacherConfig.tie_window`` is set. Thread-safe.

    Shared by every asker, as the rating window is; the values are clipped to the rating range
    before the std, so no asker's segments can make it wider than the range's own spread.
    """

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"a window of compared values needs at least 1 value, got {window}")
        self.window = window
        self._values: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()

    def scale(self, values: Sequence[float], low: float, high: float) -> float:
        """The std of the window and ``values`` (a query's own, not yet added), clipped to
        ``[low, high]``."""
        with self._lock:
            held = list(self._values)
        together = np.clip(np.asarray([*held, *values], dtype=np.float64)[-self.window :], low, high)
        return float(together.std()) if len(together) > 1 else 0.0

    def add(self, values: Sequence[float]) -> None:
        with self._lock:
            self._values.extend(v for v in values if math.isfinite(v))

    def values(self) -> np.ndarray:
        with self._lock:
            return np.fromiter(self._values, dtype=np.float64)

    def restore(self, values: np.ndarray, largest: float) -> None:
        """Resume persisted values.

        Raises:
            ValueError: a value is not finite or larger in magnitude than ``largest``.
        """
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if not np.isfinite(values).all() or (np.abs(values) > largest).any():
            raise ValueError(f"compared values must be finite and within +-{largest:g}")
        with self._lock:
            self._values.clear()
            self._values.extend(values[-self.window :].tolist())
