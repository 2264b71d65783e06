"""The k-means buffer of (state, action) pairs behind descriptions and descriptive preferences.

Mini-batch k-means on concatenated, standardised (state, action) features (paper, appendix B.3).
The buffer starts from the calibration steps and grows with the steps of every segment the oracle
replays. New steps are handed to a background thread, never clustered on the query path: it
updates the centres incrementally (``partial_fit``) and the clusters' running statistics, and every
``refit_every`` new steps re-fits on the whole buffer. Queries read an immutable ``ClusterModel``
that the thread swaps in atomically. The model and buffer persist on disk.
"""

from __future__ import annotations

import logging
import queue
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.cluster import MiniBatchKMeans
from threadpoolctl import ThreadpoolController

from common.files import quarantine, save_npz
from common.threads import lower_priority

log = logging.getLogger(__name__)

_BLAS = ThreadpoolController()
"""Inspected once: limiting threads through it is cheap, a fresh ``threadpool_limits`` is not."""

REFIT_MAX_ITER = 20
"""Iterations of a warm-started re-fit (it starts from the current centres, so few are needed)."""

_FLUSH = object()
"""Queue marker: apply every pending step now."""


@dataclass(frozen=True)
class ClusterModel:
    """One clustering, read-only.

    Attributes:
        centers: ``(k, d)`` centres in standardised feature space.
        sums_obs: ``(k, obs_dim)`` sums of member observations (flattened); sums_act ``(k, act_dim)``.
        sums_reward: ``(k,)``; counts ``(k,)`` members.
        version: increases with every update.
    """

    centers: np.ndarray
    sums_obs: np.ndarray
    sums_act: np.ndarray
    sums_reward: np.ndarray
    counts: np.ndarray
    version: int

    @property
    def n_clusters(self) -> int:
        return len(self.centers)

    def mean_rewards(self) -> np.ndarray:
        """``(k,)`` mean member reward; clusters without members get the mean over all members."""
        total = self.sums_reward.sum() / max(self.counts.sum(), 1)
        return np.where(self.counts > 0, self.sums_reward / np.maximum(self.counts, 1), total)


class Features:
    """Flattened (state, action) pairs, standardised with fixed calibration statistics."""

    def __init__(self, observations: np.ndarray, actions: np.ndarray) -> None:
        x = self.raw(observations, actions)
        self.mean = x.mean(axis=0)
        self.std = np.where(x.std(axis=0) > 1e-8, x.std(axis=0), 1.0)
        self.obs_dim = int(np.prod(observations.shape[1:]))

    @staticmethod
    def raw(observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        n = len(observations)
        return np.concatenate([observations.reshape(n, -1), actions.reshape(n, -1).astype(np.float64)], axis=1)

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        return (raw - self.mean) / self.std


def nearest(centers: np.ndarray, x: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Index of the nearest centre for each row of ``x``, ``(n,)`` int64.

    Rows go in chunks, so the ``(chunk, k)`` distance matrix bounds the memory (a whole buffer of
    200k pairs against 1000 centres would be 1.6 GB at once).
    """
    squared_centers = (centers**2).sum(1)[None, :]
    labels = np.empty(len(x), dtype=np.int64)
    for start in range(0, len(x), chunk):
        rows = x[start : start + chunk]
        # |x|^2 is the same for every centre of a row, so it does not change the argmin.
        labels[start : start + chunk] = np.argmin(squared_centers - 2 * rows @ centers.T, axis=1)
    return labels


def _statistics(
    centers: np.ndarray, scaled: np.ndarray, raw: np.ndarray, rewards: np.ndarray, obs_dim: int
) -> tuple[np.ndarray, ...]:
    k = len(centers)
    labels = nearest(centers, scaled)
    counts = np.bincount(labels, minlength=k).astype(np.float64)
    sums = np.zeros((k, raw.shape[1]))
    np.add.at(sums, labels, raw)
    sums_reward = np.bincount(labels, weights=rewards, minlength=k)
    return sums[:, :obs_dim], sums[:, obs_dim:], sums_reward, counts


class StateActionClusters:
    """The buffer, its clustering and the background thread that keeps it current.

    Args:
        observations, actions, rewards: the calibration steps (the initial buffer).
        n_clusters: k (capped by the number of initial steps).
        buffer_size: most steps kept; beyond it, reservoir sampling keeps a uniform sample.
        refit_every: new steps between full re-fits.
        min_update: new steps gathered before an incremental update (flush and stop apply the rest).
        seed: k-means and reservoir seed.
        path: where the model and buffer persist (None: not persisted).
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        *,
        n_clusters: int,
        buffer_size: int,
        refit_every: int,
        min_update: int = 1000,
        seed: int,
        path: Path | None,
    ) -> None:
        self.features = Features(observations, actions)
        self._obs_dim = self.features.obs_dim
        self._buffer_size = buffer_size
        self._refit_every = refit_every
        self._rng = np.random.default_rng(seed)
        self._path = path
        self._incoming: queue.Queue[tuple[np.ndarray, np.ndarray] | object | None] = queue.Queue(maxsize=1024)
        self._min_update = min_update
        self._state_lock = threading.Lock()  # buffer and k-means: the updating thread vs. save()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._model: ClusterModel
        self._size = self._seen = self._new_since_fit = 0
        self._raw = np.empty((0, 0))
        self._rewards = np.empty(0)
        self.dropped_batches = 0
        self.refits = 0

        if path is not None and path.is_file() and self._load_or_quarantine(path, n_clusters):
            log.info(
                "clusters: resumed %d clusters over %d buffered steps from %s", self.model.n_clusters, self._size, path
            )
            return
        raw = self.features.raw(observations, actions)
        self._raw = np.empty((buffer_size, raw.shape[1]))
        self._rewards = np.empty(buffer_size)
        self._append(raw, rewards)
        k = min(n_clusters, self._size)
        self._kmeans = MiniBatchKMeans(n_clusters=k, n_init=1, batch_size=1024, random_state=seed)
        self._refit(initial=True)

    # --- queries (any thread) -------------------------------------------------------------------

    @property
    def model(self) -> ClusterModel:
        return self._model

    def assign(self, observations: np.ndarray, actions: np.ndarray, model: ClusterModel) -> np.ndarray:
        """Cluster index ``(n,)`` of each (state, action) pair under ``model`` (e.g. ``self.model``)."""
        return nearest(model.centers, self.features.scaled(self.features.raw(observations, actions)))

    def add(self, observations: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Hand new steps to the background thread; never blocks (drops the batch if it lags)."""
        raw, rewards = self.features.raw(observations, actions), np.asarray(rewards, np.float64)
        finite = np.isfinite(raw).all(axis=1) & np.isfinite(rewards)
        if not finite.all():  # a NaN would spread to a centre and every description of its cluster
            raw, rewards = raw[finite], rewards[finite]
        try:
            self._incoming.put_nowait((raw, rewards))
        except queue.Full:
            self.dropped_batches += 1

    @property
    def buffered(self) -> int:
        return self._size

    # --- background thread ----------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="cluster-updates", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread after the steps already handed to it, and persist.

        The steps still queued go into the buffer without k-means work (no re-fit, no incremental
        update): draining a backlog of up to 1,024 batches with their re-fits took minutes after a
        heavy load, and SIGTERM waited for it. They are clustered at the next re-fit after a restart.
        """
        self._stopping.set()
        if self._thread is not None:
            self._incoming.put(None)
            self._thread.join()
            self._thread = None
        self.save()

    def flush(self) -> None:
        """Wait until every step handed over so far is in the buffer and the model.

        Raises:
            RuntimeError: the background thread was not started (nothing would ever be processed).
        """
        if self._thread is None:
            raise RuntimeError("clusters: start() the background thread before flush()")
        self._incoming.put(_FLUSH)
        self._incoming.join()

    def _run(self) -> None:
        lower_priority()  # re-fits are CPU-heavy: answering threads and workers win the cores
        # Steps are applied in updates of at least `min_update` pairs (or on flush and stop): one
        # update per small segment would compete with answering for the interpreter.
        pending: list[tuple[np.ndarray, np.ndarray]] = []
        while True:
            item = self._incoming.get()
            try:
                if isinstance(item, tuple):
                    pending.append(item)
                if pending and (item is None or item is _FLUSH or sum(len(r) for _, r in pending) >= self._min_update):
                    self._update_safely(pending)
                    pending = []
            finally:
                self._incoming.task_done()
            if item is None:
                return

    def _update_safely(self, batches: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Update with all batches at once; if that fails, batch by batch, so one bad batch does not
        take the others with it. A failure never ends the thread."""
        attempts = [batches] if len(batches) == 1 else [batches, *([b] for b in batches)]
        for attempt in attempts:
            try:
                # One BLAS/OpenMP thread: the worker processes need the cores more than k-means does.
                with self._state_lock, _BLAS.limit(limits=1):
                    self._update(np.concatenate([raw for raw, _ in attempt]), np.concatenate([r for _, r in attempt]))
                if attempt is batches:
                    return
            except Exception:
                log.exception("clusters: update failed (%d new pairs)", sum(len(r) for _, r in attempt))

    def _update(self, raw: np.ndarray, rewards: np.ndarray) -> None:
        self._append(raw, rewards)
        self._new_since_fit += len(raw)
        if self._stopping.is_set():  # buffered only (see stop)
            return
        if self._new_since_fit >= self._refit_every:
            self._refit(initial=False)
            return
        # Incremental: move the centres towards the new steps and add them to the running stats.
        scaled = self.features.scaled(raw)
        self._kmeans.partial_fit(scaled)
        old = self._model
        sums_obs, sums_act, sums_reward, counts = _statistics(
            self._kmeans.cluster_centers_, scaled, raw, rewards, self._obs_dim
        )
        self._model = ClusterModel(
            centers=self._kmeans.cluster_centers_.copy(),
            sums_obs=old.sums_obs + sums_obs,
            sums_act=old.sums_act + sums_act,
            sums_reward=old.sums_reward + sums_reward,
            counts=old.counts + counts,
            version=old.version + 1,
        )

    def _append(self, raw: np.ndarray, rewards: np.ndarray) -> None:
        """Add steps to the buffer; once it is full, reservoir sampling keeps a uniform sample of
        every step seen. Vectorised: a Python loop over the steps would hold the interpreter for
        milliseconds per update, and the answering threads would wait for it."""
        fill = min(len(raw), self._buffer_size - self._size)
        if fill > 0:
            self._raw[self._size : self._size + fill] = raw[:fill]
            self._rewards[self._size : self._size + fill] = rewards[:fill]
            self._size += fill
            self._seen += fill
        rest = len(raw) - fill
        if rest <= 0:
            return
        # Step i of the rest replaces a uniform slot of the seen + i + 1 so far, if that slot is in the buffer.
        slots = self._rng.integers(0, self._seen + 1 + np.arange(rest))
        self._seen += rest
        taken = np.flatnonzero(slots < self._buffer_size)
        if not len(taken):
            return
        # A slot drawn twice keeps the later step, as one-by-one replacement would.
        reversed_slots = slots[taken][::-1]
        _, first_in_reversed = np.unique(reversed_slots, return_index=True)
        positions = taken[len(taken) - 1 - first_in_reversed]
        self._raw[slots[positions]] = raw[fill + positions]
        self._rewards[slots[positions]] = rewards[fill + positions]

    def _refit(self, *, initial: bool) -> None:
        raw, rewards = self._raw[: self._size], self._rewards[: self._size]
        scaled = self.features.scaled(raw)
        if not initial:
            # Warm start from the current centres: faster, and cluster ids stay mostly stable.
            self._kmeans = MiniBatchKMeans(
                n_clusters=self._kmeans.n_clusters,
                init=self._model.centers,
                n_init=1,
                batch_size=1024,
                max_iter=REFIT_MAX_ITER,
                random_state=int(self._rng.integers(2**31)),
            )
        self._kmeans.fit(scaled)
        centers = self._kmeans.cluster_centers_.copy()
        sums_obs, sums_act, sums_reward, counts = _statistics(centers, scaled, raw, rewards, self._obs_dim)
        version = 0 if initial else self._model.version + 1
        self._model = ClusterModel(centers, sums_obs, sums_act, sums_reward, counts, version=version)
        self._new_since_fit = 0
        self.refits += 1
        if not initial and self._path is not None:
            self._save(self._path)  # the caller holds the state lock

    # --- persistence ----------------------------------------------------------------------------

    def save(self, *, wait: bool = True) -> bool:
        """Persist the model and buffer (atomically: write, then rename).

        Args:
            wait: wait for an update in progress; with False, skip the save instead (a re-fit can
                take a while, and persists itself when it ends).

        Returns:
            Whether it saved.
        """
        if self._path is None or not self._state_lock.acquire(blocking=wait):
            return False
        try:
            self._save(self._path)
        finally:
            self._state_lock.release()
        return True

    def _save(self, path: Path) -> None:
        m = self._model
        save_npz(
            path,
            centers=m.centers,
            sums_obs=m.sums_obs,
            sums_act=m.sums_act,
            sums_reward=m.sums_reward,
            counts=m.counts,
            version=m.version,
            raw=self._raw[: self._size],
            rewards=self._rewards[: self._size],
            seen=self._seen,
            new_since_fit=self._new_since_fit,
            buffer_size=self._buffer_size,
        )

    def _load_or_quarantine(self, path: Path, n_clusters: int) -> bool:
        """``_load``, with a file that fails validation moved aside (logged) instead of trusted."""
        try:
            return self._load(path, n_clusters)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            quarantine(path, f"{type(error).__name__}: {error}")
            return False

    def _load(self, path: Path, n_clusters: int) -> bool:
        with np.load(path, allow_pickle=False) as data:
            if data["centers"].shape[1] != len(self.features.mean) or int(data["buffer_size"]) != self._buffer_size:
                log.warning("clusters: %s was made for other dimensions or buffer size; re-fitting", path)
                return False
            if len(data["centers"]) != n_clusters and len(data["centers"]) < len(data["raw"]):
                log.warning(
                    "clusters: %s has %d clusters, %d asked; re-fitting", path, len(data["centers"]), n_clusters
                )
                return False
            _check_persisted(data, self._buffer_size)
            self._model = ClusterModel(
                data["centers"],
                data["sums_obs"],
                data["sums_act"],
                data["sums_reward"],
                data["counts"],
                version=int(data["version"]),
            )
            self._raw = np.empty((self._buffer_size, data["raw"].shape[1]))
            self._rewards = np.empty(self._buffer_size)
            self._size = len(data["raw"])
            self._raw[: self._size], self._rewards[: self._size] = data["raw"], data["rewards"]
            self._seen, self._new_since_fit = int(data["seen"]), int(data["new_since_fit"])
        self._kmeans = MiniBatchKMeans(
            n_clusters=self._model.n_clusters, init=self._model.centers, n_init=1, batch_size=1024, random_state=0
        )
        self._kmeans.partial_fit(self.features.scaled(self._raw[: min(self._size, 1024)]))
        return True


def _check_persisted(data: Any, buffer_size: int) -> None:
    """Raise ``ValueError`` unless persisted clusters are finite and consistent (a NaN centre or
    cluster reward would be answered to every asker of descriptions)."""
    arrays = {
        name: np.asarray(data[name])
        for name in ("centers", "sums_obs", "sums_act", "sums_reward", "counts", "raw", "rewards")
    }
    for name, array in arrays.items():
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            raise ValueError(f"{name} holds non-finite values")
    k = len(arrays["centers"])
    if any(len(arrays[name]) != k for name in ("sums_obs", "sums_act", "sums_reward", "counts")):
        raise ValueError("per-cluster arrays of different lengths")
    if (arrays["counts"] < 0).any():
        raise ValueError("negative cluster counts")
    if len(arrays["raw"]) != len(arrays["rewards"]) or len(arrays["raw"]) > buffer_size:
        raise ValueError(f"{len(arrays['raw'])} buffered steps, {len(arrays['rewards'])} rewards, buffer {buffer_size}")
