"""Rating bins, the return window they follow, and the calibration set."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from ground_truth.calibration import (
    N_BINS,
    CalibrationSet,
    InvalidWindowState,
    RatingBins,
    ReturnWindow,
    build_calibration_set,
)
from ground_truth.pool import Trajectory
from simulation.segments import discounted_return


def _no_skip(values: np.ndarray) -> None:
    return None


def _window(returns: np.ndarray, window: int) -> ReturnWindow:
    return ReturnWindow(np.asarray(returns, dtype=np.float64), window, _no_skip)


# --- rating bins -----------------------------------------------------------------------------


def test_ten_equal_width_bins_over_the_returns() -> None:
    bins = _window(np.array([2.0, 7.0, 12.0, 4.5]), window=0).bins()
    assert N_BINS == 10
    assert bins.edges.shape == (11,)
    np.testing.assert_allclose(np.diff(bins.edges), 1.0)  # (12 - 2) / 10
    assert bins.low == 2.0 and bins.high == 12.0
    assert bins.std == pytest.approx(np.std([2.0, 7.0, 12.0, 4.5]))


def test_lowest_return_is_1_highest_is_10_and_every_bin_is_used() -> None:
    bins = RatingBins(edges=np.linspace(0.0, 10.0, 11), std=1.0, skip_threshold=None)
    assert bins.rating(0.0) == 1
    assert bins.rating(10.0) == 10
    assert [bins.rating(k + 0.5) for k in range(10)] == list(range(1, 11))


def test_returns_outside_the_range_are_clipped() -> None:
    bins = RatingBins(edges=np.linspace(-5.0, 5.0, 11), std=1.0, skip_threshold=None)
    assert bins.rating(-1e9) == 1 and bins.rating(-5.0001) == 1
    assert bins.rating(5.0001) == 10 and bins.rating(1e9) == 10


def test_ratings_are_monotone_integers_in_1_to_10() -> None:
    bins = RatingBins(edges=np.linspace(-3.0, 17.0, 11), std=1.0, skip_threshold=None)
    values = np.linspace(-10.0, 25.0, 2001)
    ratings = [bins.rating(v) for v in values]
    assert all(isinstance(r, int) for r in ratings)
    assert min(ratings) == 1 and max(ratings) == 10
    assert all(b >= a for a, b in itertools.pairwise(ratings))
    assert set(ratings) == set(range(1, 11))


def test_a_degenerate_distribution_still_makes_valid_bins() -> None:
    bins = _window(np.array([3.0, 3.0, 3.0]), window=0).bins()
    assert bins.high > bins.low
    assert bins.rating(3.0) == 1 and bins.rating(4.0) == 10


def test_fewer_than_two_calibration_returns_are_refused() -> None:
    with pytest.raises(ValueError, match="at least two segments"):
        _window(np.array([1.0]), window=10)


def test_bins_carry_the_skip_threshold_of_their_returns_clipped_to_their_range() -> None:
    window = ReturnWindow(np.arange(10.0), 100, lambda v: float(np.median(v)))
    assert window.bins().skip_threshold == pytest.approx(4.5)
    window.add([100.0] * 10)
    high = window.bins().high  # 9 + 10 % of the width: ten returns in a window of 100
    assert high == pytest.approx(9.9)
    assert window.bins().skip_threshold == pytest.approx(np.median([*range(10), *[high] * 10]))


# --- the window the bins follow --------------------------------------------------------------


def test_bins_follow_online_returns() -> None:
    calibration = np.linspace(0.0, 10.0, 50)
    window = _window(calibration, window=50)
    before = window.bins()
    assert before.rating(20.0) == 10
    window.add(list(np.linspace(20.0, 30.0, 50)))  # displaces every calibration return
    after = window.bins()
    assert after.low == pytest.approx(20.0) and after.high == pytest.approx(30.0)
    assert after.rating(20.0) == 1 and after.rating(10.0) == 1
    assert window.online_count == 50


def test_bins_move_gradually_while_the_window_still_holds_calibration_returns() -> None:
    window = _window(np.linspace(0.0, 10.0, 100), window=100)
    window.add([40.0] * 10)
    bins = window.bins()
    # Ten returns in a window of 100 widen the range by at most 10 % of its width (WIDENING 1).
    assert bins.high == pytest.approx(11.0)
    assert bins.rating(40.0) == 10
    values = window.values()
    # Ten calibration returns were displaced, drawn at random (calibration returns are ordered by
    # source, so displacing a tail first would bias the bins towards the other sources).
    assert len(values) == 100 and (values <= 10.0).sum() == 90 and (values == 40.0).sum() == 10
    assert 0.0 <= bins.low <= np.linspace(0.0, 10.0, 100)[10]


def test_window_zero_keeps_the_calibration_bins() -> None:
    calibration = np.linspace(0.0, 10.0, 50)
    window = _window(calibration, window=0)
    edges = window.bins().edges.copy()
    window.add(list(np.linspace(100.0, 200.0, 500)))
    assert np.array_equal(window.bins().edges, edges)
    assert window.online_count == 0
    assert len(window.values()) == 50
    window.restore_online(np.array([1e6, 2e6]), 2, 1e6, 2e6, 1e9)  # a persisted window does not unfix them either
    assert np.array_equal(window.bins().edges, edges)


def test_window_keeps_at_most_maxlen_returns() -> None:
    window = _window(np.linspace(0.0, 1.0, 30), window=8)
    assert len(window.values()) == 8  # the most recent calibration returns stand in
    window.add([float(i) for i in range(100, 120)])
    values = window.values()
    assert len(values) == 8
    assert np.array_equal(values, np.arange(112.0, 120.0))
    assert window.online_count == 20


def test_adding_nothing_changes_nothing() -> None:
    window = _window(np.linspace(0.0, 1.0, 30), window=8)
    bins = window.bins()
    window.add([])
    assert window.bins() is bins and window.online_count == 0


def test_restore_online_resumes_a_persisted_window() -> None:
    original = _window(np.linspace(0.0, 10.0, 20), window=30)
    original.add([15.0, 25.0, 35.0])
    resumed = _window(np.linspace(0.0, 10.0, 20), window=30)
    resumed.restore_online(original.values(), original.online_count, *original.range, largest=1e3)
    assert np.array_equal(resumed.values(), original.values())
    assert np.array_equal(resumed.bins().edges, original.bins().edges)
    assert resumed.online_count == 3


# --- the calibration set ---------------------------------------------------------------------


def _trajectory(source: str, episode_lengths: list[int], offset: float = 0.0) -> Trajectory:
    """Rewards ``offset + step index``, so a segment's rewards tell where it was cut."""
    n = sum(episode_lengths)
    ends = np.zeros(n, dtype=bool)
    ends[np.cumsum(episode_lengths) - 1] = True
    rng = np.random.default_rng(len(source))
    return Trajectory(
        source=source,
        observations=rng.normal(size=(n, 4)),
        actions=rng.uniform(-1, 1, size=(n, 2)).astype(np.float32),
        rewards=offset + np.arange(n, dtype=np.float64),
        episode_ends=ends,
    )


@pytest.fixture(scope="module")
def trajectories() -> list[Trajectory]:
    return [_trajectory("ckpt", [7, 30, 3, 60]), _trajectory("random", [12, 12, 76], offset=1000.0)]


@pytest.fixture(scope="module")
def calibration(trajectories: list[Trajectory]) -> CalibrationSet:
    return build_calibration_set(
        trajectories, segment_length=10, segments_per_source=200, gamma=0.9, fingerprint="fp", seed=3
    )


def test_segments_are_cut_within_episodes(trajectories: list[Trajectory], calibration: CalibrationSet) -> None:
    assert len(calibration) == 400
    assert calibration.segment_rewards.shape == (400, 10)
    assert calibration.sources == ("ckpt", "random")
    assert np.array_equal(np.bincount(calibration.segment_sources), [200, 200])
    truncated = 0
    for rewards, length, source in zip(
        calibration.segment_rewards, calibration.segment_lengths, calibration.segment_sources, strict=True
    ):
        trajectory = trajectories[source]
        start = int(rewards[0] - (1000.0 if source == 1 else 0.0))
        np.testing.assert_array_equal(rewards[:length], trajectory.rewards[start : start + length])
        assert np.all(rewards[length:] == 0.0)
        assert 1 <= length <= 10
        # No episode end before the segment's last step; and a short one ends exactly at an episode end.
        assert not trajectory.episode_ends[start : start + length - 1].any()
        if length < 10:
            truncated += 1
            assert trajectory.episode_ends[start + length - 1]
    assert truncated > 0, "with 3- and 7-step episodes some segments must be truncated"


def test_calibration_steps_are_every_step_of_every_source(
    trajectories: list[Trajectory], calibration: CalibrationSet
) -> None:
    assert np.array_equal(calibration.observations, np.concatenate([t.observations for t in trajectories]))
    assert np.array_equal(calibration.actions, np.concatenate([t.actions for t in trajectories]))
    assert np.array_equal(calibration.rewards, np.concatenate([t.rewards for t in trajectories]))


def test_segment_values_are_gamma_discounted_over_each_segment_only(calibration: CalibrationSet) -> None:
    assert calibration.gamma == 0.9
    values = calibration.segment_values(lambda r: discounted_return(r, calibration.gamma))
    for value, rewards, length in zip(values, calibration.segment_rewards, calibration.segment_lengths, strict=True):
        expected = sum(0.9**t * rewards[t] for t in range(length))
        assert value == pytest.approx(expected)
    # The value function sees exactly the segment's steps, never the zero padding.
    lengths = calibration.segment_values(lambda r: float(len(r)))
    assert np.array_equal(lengths, calibration.segment_lengths)


def test_discounted_return() -> None:
    assert discounted_return(np.array([1.0, 1.0, 1.0]), 0.5) == pytest.approx(1.75)
    assert discounted_return(np.array([2.0, 0.0, 4.0]), 0.9) == pytest.approx(2.0 + 0.81 * 4.0)


def test_the_same_seed_cuts_the_same_segments(trajectories: list[Trajectory], calibration: CalibrationSet) -> None:
    again = build_calibration_set(
        trajectories, segment_length=10, segments_per_source=200, gamma=0.9, fingerprint="fp", seed=3
    )
    other = build_calibration_set(
        trajectories, segment_length=10, segments_per_source=200, gamma=0.9, fingerprint="fp", seed=4
    )
    assert np.array_equal(again.segment_rewards, calibration.segment_rewards)
    assert not np.array_equal(other.segment_rewards, calibration.segment_rewards)


def test_calibration_set_save_load_round_trip(calibration: CalibrationSet, tmp_path: Path) -> None:
    path = tmp_path / "deep" / "calibration.npz"
    calibration.save(path)
    assert path.is_file() and not list(path.parent.glob("*.partial*"))
    loaded = CalibrationSet.load(path)
    for name in ("segment_rewards", "segment_lengths", "segment_sources", "observations", "actions", "rewards"):
        original, restored = getattr(calibration, name), getattr(loaded, name)
        assert restored.dtype == original.dtype, name
        assert np.array_equal(restored, original), name
    assert loaded.sources == calibration.sources
    assert loaded.gamma == calibration.gamma
    assert loaded.fingerprint == calibration.fingerprint
    assert len(loaded) == len(calibration)


# --- a shared window no asker can stretch ------------------------------------------------------


def _walker_like_returns(n: int, seed: int = 0) -> np.ndarray:
    """Returns of random behaviour, checkpoints and experts, as a Walker2d calibration set has."""
    rng = np.random.default_rng(seed)
    parts = [
        rng.uniform(-8.0, 20.0, n // 3),
        rng.uniform(20.0, 200.0, n // 3),
        rng.uniform(200.0, 267.0, n - 2 * (n // 3)),
    ]
    return np.concatenate(parts)


@pytest.mark.parametrize("extreme", [1e6, -1e6, 3e38, -3e38])
def test_a_hundred_extreme_returns_move_no_reference_rating_by_more_than_one_bin(extreme: float) -> None:
    window = _window(_walker_like_returns(10_000), window=10_000)
    references = [0.0, 10.0, 120.0, 200.0, 260.0]  # random, checkpoints, expert
    before = [window.bins().rating(r) for r in references]
    for batch in (1, 1, 8, 10, 30, 50):  # 100 in all, alone and in batches
        window.add([extreme] * batch)
    bins = window.bins()
    after = [bins.rating(r) for r in references]
    assert np.isfinite(bins.edges).all() and np.isfinite(bins.std)
    assert max(abs(a - b) for a, b in zip(before, after, strict=True)) <= 1, (before, after, bins.edges)
    assert bins.rating(extreme) == (10 if extreme > 0 else 1)


def test_non_finite_returns_never_enter_the_window() -> None:
    window = _window(np.linspace(0.0, 10.0, 50), window=50)
    window.add([float("nan"), float("inf"), -float("inf")])
    assert window.online_count == 0 and np.isfinite(window.values()).all()


def test_ordinary_returns_give_the_papers_bins_exactly() -> None:
    """Within the range, or widening slowly, the edges are the window's minimum and maximum."""
    window = _window(_walker_like_returns(1000), window=1000)
    rng = np.random.default_rng(1)
    for _ in range(20):
        window.add(list(rng.uniform(-5.0, 275.0, 16)))  # an agent a little past the experts
        values = window.values()
        assert np.array_equal(window.bins().edges, np.linspace(values.min(), values.max(), 11))


@pytest.mark.parametrize(
    ("returns", "count", "low", "high", "match"),
    [
        (np.array([1.0, np.nan]), 1, 1.0, 1.0, "non-finite"),
        (np.array([1.0, 5e9]), 1, 1.0, 5e9, "plausible"),
        (np.array([1.0, 2.0]), -3, 1.0, 2.0, "online count"),
        (np.array([1.0, 2.0]), 1, 0.0, 2.0, "range"),
        (np.ones(40), 1, 1.0, 1.0, "window holds"),
    ],
)
def test_a_persisted_window_that_cannot_be_ours_is_refused(
    returns: np.ndarray, count: int, low: float, high: float, match: str
) -> None:
    window = _window(np.linspace(0.0, 10.0, 20), window=30)
    with pytest.raises(InvalidWindowState, match=match):
        window.restore_online(returns, count, low, high, largest=1e6)
