"""Real members of the world's clusters, for people to see what a cluster of (state, action) pairs is.

The world's k-means buffer holds features of pairs only, not simulator states, so it cannot be
rendered. The labelling server keeps its own pieces of behaviour whose start states it knows:

- the calibration policies (every checkpoint, every expert, random actions) run again with the
  calibration's own seeds in a worker process (``labelling_server.rollouts``): in deterministic
  environments (MuJoCo, Meta-World) these are the very steps the buffer started from;
- the segments of the queries it was asked about (the plausible ones, as the world's buffer takes
  them), the most recent up to a budget of steps.

Each pair of a piece is assigned to the nearest centre of the current ``ClusterModel`` in the
world's own standardised feature space; a cluster's representatives are its pairs nearest its
centre, at most one per stretch of ``spacing`` steps of a piece (two neighbouring steps would
look the same). A representative is shown as a short clip around its step (``Member.clip_spec``).
The model moves a little with every update of the buffer; a cluster keeps the members it was shown
with while they stay among its ``STICKY`` times as many nearest pairs, so that their clips, once
rendered, serve the next queries too.
"""

from __future__ import annotations

import functools
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ground_truth.clusters import ClusterModel, Features, nearest
from labelling_server.render import clip_key
from protocol import SimState

STICKY = 5
"""A member shown before is shown again while it is among this many times ``n`` nearest pairs."""


@dataclass(frozen=True)
class Piece:
    """Behaviour the labelling server can render.

    Attributes:
        start: the state before ``actions[0]``.
        observations: ``(T, *obs_shape)``, ``observations[t]`` where ``actions[t]`` was taken.
        actions: ``(T, ...)`` as passed to ``env.step``.
        counted: the first ``counted`` pairs are members of clusters; the rest is context for the
            clips of the last ones (a run is cut into pieces that overlap by that context).
    """

    start: SimState
    observations: np.ndarray
    actions: np.ndarray
    counted: int

    @functools.cached_property
    def key(self) -> str:
        """What it is (its start state and actions): the same behaviour asked about twice is one."""
        return clip_key(self.start, self.actions)

    def __post_init__(self) -> None:
        if len(self.observations) != len(self.actions) or not 0 < self.counted <= len(self.actions):
            raise ValueError(
                f"a piece has {len(self.observations)} observations, {len(self.actions)} actions and "
                f"{self.counted} counted pairs: one action per observation, 1 to all of them counted"
            )


@dataclass(frozen=True)
class Member:
    """Pair ``step`` of ``piece``, ``distance`` (squared, standardised units) from its cluster's centre."""

    piece: Piece
    step: int
    distance: float

    def clip_spec(self, before: int, after: int) -> tuple[SimState, np.ndarray, int, int]:
        """A clip around the pair: ``(start, actions, skip, mark)`` for ``RenderPool.clip(start,
        actions, skip)``, whose frame ``mark`` is the state where the pair's action was taken.
        ``before`` and ``after``: steps shown on either side (fewer at a piece's ends)."""
        skip = max(0, self.step - before)
        actions = self.piece.actions[: self.step + after]
        return self.piece.start, actions, skip, self.step - skip


class ClusterMembers:
    """Pieces whose pairs represent the clusters, and the nearest of them per cluster (thread-safe).

    Args:
        features: the world's feature scaling (``StateActionClusters.features``).
        seen_steps: most pairs kept from the queries' segments (the oldest go first); pieces of the
            calibration policies are kept for good.
    """

    def __init__(self, features: Features, seen_steps: int = 20_000) -> None:
        self._features = features
        self._seen_steps = seen_steps
        self._lock = threading.Lock()
        self._kept: list[Piece] = []
        self._seen: deque[Piece] = deque()
        self._seen_total = 0
        self._index: _Index | None = None
        self._shown: dict[int, list[Member]] = {}

    def add(self, pieces: Sequence[Piece], *, keep: bool = False) -> None:
        """Add pieces: for good (``keep``: the calibration policies' runs) or among the recent ones."""
        if not pieces:
            return
        with self._lock:
            if keep:
                self._kept.extend(pieces)
            else:
                for piece in pieces:
                    self._seen.append(piece)
                    self._seen_total += piece.counted
                while self._seen_total > self._seen_steps and len(self._seen) > 1:
                    self._seen_total -= self._seen.popleft().counted
            self._index = None

    @property
    def pairs(self) -> int:
        """Pairs that may be shown as members."""
        with self._lock:
            return sum(p.counted for p in self._kept) + self._seen_total

    def nearest(
        self, model: ClusterModel, cluster_id: int, n: int, spacing: int, besides: str | None = None
    ) -> list[Member]:
        """Up to ``n`` members of cluster ``cluster_id`` under ``model``, nearest its centre first,
        no two within ``spacing`` steps of each other in one piece, none of the piece with ``key``
        ``besides`` (the segment the members are shown beside: its own steps are shown already)."""
        index = self._index_for(model)
        if index is None:
            return []
        rows = index.rows_of(cluster_id)
        near = {int(row) for row in rows[: STICKY * n]}
        with self._lock:
            before = self._shown.get(cluster_id, [])
        chosen: list[Member] = []
        for member in before:
            row = index.first_row.get(id(member.piece))
            if row is not None and row + member.step in near and len(chosen) < n and member.piece.key != besides:
                chosen.append(Member(member.piece, member.step, float(index.distance[row + member.step])))
        for row in rows:
            if len(chosen) >= n:
                break
            piece, step = index.pieces[index.piece_of[row]], int(index.step_of[row])
            if any(m.piece is piece and abs(m.step - step) < spacing for m in chosen) or piece.key == besides:
                continue
            chosen.append(Member(piece, step, float(index.distance[row])))
        chosen.sort(key=lambda m: m.distance)
        with self._lock:
            self._shown[cluster_id] = chosen
        return chosen

    def _index_for(self, model: ClusterModel) -> _Index | None:
        with self._lock:
            index = self._index
            if index is not None and index.model is model:
                return index
            pieces = [*self._kept, *self._seen]
        if not pieces:
            return None
        index = _Index.build(self._features, pieces, model)  # outside the lock: a few ms to a few 100 ms
        with self._lock:
            if self._index is None or self._index.model is not model:
                self._index = index
        return index


@dataclass(frozen=True)
class _Index:
    """Every counted pair of some pieces, sorted by cluster, then by distance to its centre."""

    model: ClusterModel
    pieces: list[Piece]
    piece_of: np.ndarray
    step_of: np.ndarray
    distance: np.ndarray
    order: np.ndarray
    bounds: np.ndarray
    """``order[bounds[c]:bounds[c + 1]]``: the rows of cluster ``c``, nearest first."""
    first_row: dict[int, int]
    """The row of each piece's first pair, by the piece's ``id``."""

    @classmethod
    def build(cls, features: Features, pieces: list[Piece], model: ClusterModel) -> _Index:
        observations = np.concatenate([p.observations[: p.counted] for p in pieces]).astype(np.float64)
        actions = np.concatenate([p.actions[: p.counted] for p in pieces])
        x = features.scaled(features.raw(observations, actions))
        labels = nearest(model.centers, x)
        distance = ((x - model.centers[labels]) ** 2).sum(axis=1)
        piece_of = np.concatenate([np.full(p.counted, i, dtype=np.int32) for i, p in enumerate(pieces)])
        step_of = np.concatenate([np.arange(p.counted, dtype=np.int32) for p in pieces])
        order = np.lexsort((distance, labels))
        bounds = np.searchsorted(labels[order], np.arange(model.n_clusters + 1))
        offsets = np.cumsum([0, *(p.counted for p in pieces[:-1])])
        first_row = {id(p): int(offset) for p, offset in zip(pieces, offsets, strict=True)}
        return cls(model, pieces, piece_of, step_of, distance, order, bounds, first_row)

    def rows_of(self, cluster_id: int) -> np.ndarray:
        if not 0 <= cluster_id < len(self.bounds) - 1:
            return np.zeros(0, dtype=np.int64)
        return self.order[self.bounds[cluster_id] : self.bounds[cluster_id + 1]]
