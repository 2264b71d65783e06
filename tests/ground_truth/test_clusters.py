"""The k-means buffer behind descriptions: initial fit, background updates, re-fits, persistence."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from ground_truth.clusters import StateActionClusters

CENTRES = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [8.0, 0.0, 0.0, 0.0, 0.5, 0.0],
        [0.0, 8.0, 0.0, 0.0, 0.0, 0.5],
        [0.0, 0.0, 8.0, 8.0, -0.5, -0.5],
    ]
)
"""Four well-separated blobs in (4 observation + 2 action) dimensions."""


def _blobs(
    n: int, seed: int, blobs: tuple[int, ...] = (0, 1, 2, 3), reward: float | None = None
) -> tuple[np.ndarray, ...]:
    """``n`` steps drawn round the given blobs; reward = the blob's index unless ``reward`` is given."""
    rng = np.random.default_rng(seed)
    which = np.asarray(blobs)[np.arange(n) % len(blobs)]
    x = CENTRES[which] + rng.normal(scale=0.3, size=(n, 6)) * np.array([1, 1, 1, 1, 0.1, 0.1])
    rewards = which.astype(np.float64) if reward is None else np.full(n, reward)
    return x[:, :4].copy(), x[:, 4:].astype(np.float32), rewards


def _make(
    n: int = 400,
    *,
    n_clusters: int = 4,
    buffer_size: int = 10_000,
    refit_every: int = 10**9,
    path: Path | None = None,
    seed: int = 0,
) -> StateActionClusters:
    observations, actions, rewards = _blobs(n, seed=1)
    clusters = StateActionClusters(
        observations,
        actions,
        rewards,
        n_clusters=n_clusters,
        buffer_size=buffer_size,
        refit_every=refit_every,
        seed=seed,
        path=path,
    )
    clusters.start()
    return clusters


@pytest.fixture
def clusters() -> Iterator[StateActionClusters]:
    c = _make()
    yield c
    c.stop()


def _cluster_of_blob(clusters: StateActionClusters, blob: int) -> int:
    obs, act = CENTRES[blob, :4][None], CENTRES[blob, 4:][None].astype(np.float32)
    return int(clusters.assign(obs, act, clusters.model)[0])


# --- initial fit -----------------------------------------------------------------------------


def test_initial_fit_finds_the_blobs_and_their_statistics(clusters: StateActionClusters) -> None:
    model = clusters.model
    assert model.n_clusters == 4 and model.version == 0 and clusters.refits == 1
    assert clusters.buffered == 400 and model.counts.sum() == 400
    observations, actions, rewards = _blobs(400, seed=1)
    labels = clusters.assign(observations, actions, model)
    assert labels.shape == (400,) and labels.dtype == np.int64
    # One cluster per blob, and the statistics are those of the members the model assigns.
    assert len({_cluster_of_blob(clusters, b) for b in range(4)}) == 4
    for k in range(4):
        members = labels == k
        assert model.counts[k] == members.sum()
        assert model.mean_rewards()[k] == pytest.approx(rewards[members].mean())
        np.testing.assert_allclose(model.sums_obs[k] / model.counts[k], observations[members].mean(0))
        np.testing.assert_allclose(model.sums_act[k] / model.counts[k], actions[members].mean(0), rtol=1e-6)
    assert sorted(model.mean_rewards().round(6)) == [0.0, 1.0, 2.0, 3.0]


def test_k_is_capped_by_the_number_of_initial_steps() -> None:
    clusters = _make(n=12, n_clusters=50)
    try:
        assert clusters.model.n_clusters == 12
    finally:
        clusters.stop()


# --- background updates --------------------------------------------------------------------------


def test_add_then_flush_grows_the_buffer_and_the_model_version(clusters: StateActionClusters) -> None:
    before = clusters.model
    observations, actions, rewards = _blobs(50, seed=2)
    clusters.add(observations, actions, rewards)
    clusters.flush()
    after = clusters.model
    assert clusters.buffered == 450
    assert after.version == before.version + 1 and after is not before
    assert after.counts.sum() == 450
    assert after.sums_reward.sum() == pytest.approx(before.sums_reward.sum() + rewards.sum())
    # The model queries read is immutable: the old one is untouched.
    assert before.counts.sum() == 400


def test_running_statistics_move_towards_the_added_steps(clusters: StateActionClusters) -> None:
    blob0 = _cluster_of_blob(clusters, 0)
    means = clusters.model.mean_rewards().copy()
    n0 = clusters.model.counts[blob0]
    observations, actions, rewards = _blobs(100, seed=3, blobs=(0,), reward=10.0)
    clusters.add(observations, actions, rewards)
    clusters.flush()
    model = clusters.model
    assert model.mean_rewards()[blob0] == pytest.approx(10.0 * 100 / (n0 + 100))
    others = [k for k in range(4) if k != blob0]
    np.testing.assert_allclose(model.mean_rewards()[others], means[others])
    # The centre of blob 0 stays at blob 0 (the new steps are there too).
    assert _cluster_of_blob(clusters, 0) == blob0


def test_a_refit_happens_after_refit_every_new_steps() -> None:
    clusters = _make(refit_every=100)
    try:
        for seed in (10, 11):  # 60 + 60 >= 100
            clusters.add(*_blobs(60, seed=seed))
            clusters.flush()
            if seed == 10:
                assert clusters.refits == 1 and clusters.model.version == 1  # incremental only
        assert clusters.refits == 2 and clusters.model.version == 2
        # A re-fit recomputes the statistics over the whole buffer.
        assert clusters.model.counts.sum() == clusters.buffered == 520
        clusters.add(*_blobs(60, seed=12))
        clusters.flush()
        assert clusters.refits == 2, "the count restarts after a re-fit"
    finally:
        clusters.stop()


POISON = -999.0
"""A reward that makes the injected fault below fail an update."""


def _fail_on_poison(clusters: StateActionClusters, monkeypatch: pytest.MonkeyPatch) -> None:
    """Inject a fault: an update whose rewards hold ``POISON`` raises (as a k-means failure would)."""
    update = clusters._update

    def failing(raw: np.ndarray, rewards: np.ndarray) -> None:
        if np.any(rewards == POISON):
            raise RuntimeError("injected failure")
        update(raw, rewards)

    monkeypatch.setattr(clusters, "_update", failing)


def test_a_failed_update_does_not_stop_the_thread(
    clusters: StateActionClusters, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    _fail_on_poison(clusters, monkeypatch)
    observations, actions, rewards = _blobs(20, seed=4)
    with caplog.at_level(logging.ERROR, logger="ground_truth.clusters"):
        clusters.add(observations, actions, np.full(20, POISON))
        clusters.flush()
    assert "update failed" in caplog.text
    assert clusters.model.version == 0 and clusters.buffered == 400
    clusters.add(observations, actions, rewards)
    clusters.flush()
    assert clusters.model.version == 1 and clusters.buffered == 420


def test_a_failed_batch_does_not_take_the_batches_queued_with_it(monkeypatch: pytest.MonkeyPatch) -> None:
    observations, actions, rewards = _blobs(400, seed=1)
    clusters = StateActionClusters(
        observations, actions, rewards, n_clusters=4, buffer_size=10_000, refit_every=10**9, seed=0, path=None
    )
    _fail_on_poison(clusters, monkeypatch)
    bad, good = _blobs(20, seed=4), _blobs(30, seed=5)
    clusters.add(bad[0], bad[1], np.full(20, POISON))
    clusters.add(*good)
    clusters.start()  # both batches are waiting: the thread takes them together
    try:
        clusters.flush()
        assert clusters.model.counts.sum() == 430, "the good batch must reach the model"
    finally:
        clusters.stop()


def test_add_never_blocks_and_counts_dropped_batches() -> None:
    observations, actions, rewards = _blobs(400, seed=1)
    clusters = StateActionClusters(
        observations, actions, rewards, n_clusters=4, buffer_size=1000, refit_every=10**9, seed=0, path=None
    )  # not started: nothing drains the queue
    one = _blobs(1, seed=5)
    for _ in range(1024 + 3):
        clusters.add(*one)
    assert clusters.dropped_batches == 3


# --- the reservoir -------------------------------------------------------------------------------


def test_reservoir_keeps_buffer_size_as_a_uniform_sample() -> None:
    observations, actions, _ = _blobs(200, seed=1)
    clusters = StateActionClusters(
        observations, actions, np.zeros(200), n_clusters=4, buffer_size=300, refit_every=900, seed=0, path=None
    )
    clusters.start()
    try:
        for seed in range(9):
            obs, act, _ = _blobs(100, seed=20 + seed)
            clusters.add(obs, act, np.ones(100))
            clusters.flush()
            assert clusters.buffered == 300
        # The 900th new step triggered a re-fit over the buffer: its statistics are the buffer's.
        assert clusters.refits == 2
        model = clusters.model
        assert model.counts.sum() == 300
        share_of_new_steps = model.sums_reward.sum() / 300
        assert share_of_new_steps == pytest.approx(900 / 1100, abs=0.08)
    finally:
        clusters.stop()


def test_reservoir_replaces_as_one_step_at_a_time_would() -> None:
    """The vectorised reservoir gives the buffer that replacing step by step gives with the same
    draws, including a slot drawn twice in one batch (the later step stays)."""
    observations, actions, _ = _blobs(40, seed=1)
    clusters = StateActionClusters(
        observations, actions, np.zeros(40), n_clusters=4, buffer_size=50, refit_every=10**9, seed=3, path=None
    )
    new_obs, new_act, _ = _blobs(400, seed=2)
    rewards = np.arange(400, dtype=np.float64) + 1.0  # each step is told apart by its reward
    expected_rewards = clusters._rewards[:50].copy()
    expected_rewards[40:50] = rewards[:10]
    draws = np.random.default_rng(3)
    draws.__setstate__(clusters._rng.__getstate__())  # the draws the buffer is about to make
    slots = draws.integers(0, 50 + 1 + np.arange(390))
    assert len(np.unique(slots[slots < 50])) < np.sum(slots < 50), "the case of a slot drawn twice is covered"
    for i, slot in enumerate(slots):
        if slot < 50:
            expected_rewards[slot] = rewards[10 + i]

    clusters._append(clusters.features.raw(new_obs, new_act), rewards)

    assert clusters.buffered == 50 and clusters._seen == 440
    assert np.array_equal(clusters._rewards[:50], expected_rewards)
    rows = {float(r): i for i, r in enumerate(rewards)}
    raw_new = clusters.features.raw(new_obs, new_act)
    for slot in np.flatnonzero(expected_rewards > 0):
        assert np.array_equal(clusters._raw[slot], raw_new[rows[float(expected_rewards[slot])]])


def test_an_initial_buffer_larger_than_buffer_size_is_sampled_down() -> None:
    observations, actions, rewards = _blobs(400, seed=1)
    clusters = StateActionClusters(
        observations, actions, rewards, n_clusters=4, buffer_size=150, refit_every=10**9, seed=0, path=None
    )
    assert clusters.buffered == 150 and clusters.model.counts.sum() == 150


# --- persistence ---------------------------------------------------------------------------------


def test_save_and_reload_give_the_same_model_and_answers(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "state" / "clusters.npz"
    original = _make(path=path)
    original.add(*_blobs(80, seed=6))
    original.flush()
    original.stop()  # persists
    assert path.is_file()
    saved = original.model

    with caplog.at_level(logging.INFO, logger="ground_truth.clusters"):
        reloaded = _make(path=path)
    try:
        assert "resumed" in caplog.text
        model = reloaded.model
        assert np.array_equal(model.centers, saved.centers)
        assert np.array_equal(model.counts, saved.counts)
        assert np.array_equal(model.sums_obs, saved.sums_obs)
        assert np.array_equal(model.sums_reward, saved.sums_reward)
        assert model.version == saved.version
        assert reloaded.buffered == original.buffered == 480
        queries = _blobs(200, seed=7)
        assert np.array_equal(
            reloaded.assign(queries[0], queries[1], model), original.assign(queries[0], queries[1], saved)
        )
        # And it goes on learning from where it was.
        reloaded.add(*_blobs(10, seed=8))
        reloaded.flush()
        assert reloaded.model.version == saved.version + 1 and reloaded.buffered == 490
    finally:
        reloaded.stop()


def test_a_saved_model_for_another_k_is_refitted(tmp_path: Path) -> None:
    path = tmp_path / "clusters.npz"
    _make(path=path).stop()
    other = _make(path=path, n_clusters=3)
    try:
        assert other.model.n_clusters == 3 and other.model.version == 0
    finally:
        other.stop()


def test_a_refit_persists_the_new_model(tmp_path: Path) -> None:
    path = tmp_path / "clusters.npz"
    clusters = _make(path=path, refit_every=50)
    try:
        assert not path.exists()  # the initial fit is not saved by itself
        clusters.add(*_blobs(50, seed=9))
        clusters.flush()
        assert clusters.refits == 2 and path.is_file()
        with np.load(path) as data:
            assert int(data["version"]) == clusters.model.version
    finally:
        clusters.stop()


def test_stop_buffers_a_backlog_without_clustering_it_and_persists(tmp_path: Path) -> None:
    """Issue 19, point 5: SIGTERM after a heavy load waited while the thread re-fitted its way
    through up to 1,024 queued batches."""
    observations, actions, rewards = _blobs(2000, seed=1)
    clusters = StateActionClusters(observations, actions, rewards, n_clusters=200, buffer_size=500_000,
                                   refit_every=2000, seed=0, path=tmp_path / "clusters.npz")  # fmt: skip
    for i in range(400):  # not started yet: 400 batches of 1,000 steps wait, a re-fit due every 2
        clusters.add(*_blobs(1000, seed=10 + i))
    refits, version = clusters.refits, clusters.model.version
    clusters.start()
    started = time.perf_counter()
    clusters.stop()
    assert time.perf_counter() - started < 10.0
    assert clusters.buffered == 2000 + 400 * 1000  # nothing lost
    assert clusters.refits - refits <= 2 and clusters.model.version - version <= 2
    resumed = StateActionClusters(observations, actions, rewards, n_clusters=200, buffer_size=500_000,
                                  refit_every=2000, seed=0, path=tmp_path / "clusters.npz")  # fmt: skip
    assert resumed.buffered == clusters.buffered
