"""Policies the labelling server runs itself, in a ``spawn``-started worker process.

Two jobs, both beyond what the world offers: rollouts of training checkpoints from given start
states (behaviours to choose among, ``labelling_server.behaviours``; the world loads checkpoints
for its calibration only), and runs of the calibration policies from reset, cut into ``Piece``s
whose start states are kept (cluster members, ``labelling_server.members``). Stepping simulators
and policies holds the interpreter for milliseconds a step, so it never runs on the threads that
take queries or serve pages.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import numpy as np

from common.threads import BACKGROUND_NICE
from experts.loading import Expert, load_expert
from labelling_server.members import Piece
from labelling_server.render import exit_with_parent, started_workers, stop_workers
from protocol import SimState
from simulation.simulators import Rollout, Simulator, make_simulator, rollout_batch

MAX_BATCHED_SIMS = 16
"""Most simulators the worker steps in lockstep for one policy."""


class _Worker:
    def __init__(self, env_id: str) -> None:
        self.env_id = env_id
        self.sims: list[Simulator] = []
        self.policies: dict[Path, Expert] = {}

    def sims_for(self, n: int) -> list[Simulator]:
        while len(self.sims) < n:
            self.sims.append(make_simulator(self.env_id))
        return self.sims[:n]

    def policy(self, path: Path) -> Expert:
        if path not in self.policies:
            self.policies[path] = load_expert(path)
        return self.policies[path]


_WORKER: _Worker | None = None


def _init_worker(env_id: str, background: bool, parent: int) -> None:
    global _WORKER
    exit_with_parent(parent)
    if background:
        os.nice(BACKGROUND_NICE)  # the whole process: it only ever does background work
    _WORKER = _Worker(env_id)


def _preload_in_worker(paths: list[Path]) -> None:
    assert _WORKER is not None, "rollout worker not initialised"
    _WORKER.sims_for(1)
    for path in paths:
        _WORKER.policy(path)


def _rollouts_in_worker(paths: list[Path], starts: list[SimState], horizon: int) -> list[list[Rollout]]:
    assert _WORKER is not None, "rollout worker not initialised"
    per_policy = []
    for path in paths:
        act = _WORKER.policy(path).act
        rollouts: list[Rollout] = []
        for first in range(0, len(starts), MAX_BATCHED_SIMS):
            batch = starts[first : first + MAX_BATCHED_SIMS]
            rollouts.extend(rollout_batch(_WORKER.sims_for(len(batch)), batch, horizon, act))
        per_policy.append(rollouts)
    return per_policy


def _pieces_in_worker(source: Path | None, steps: int, seed: int, length: int, context: int) -> list[Piece]:
    """Run ``source`` (random actions: None) as ``GroundTruth.collect`` does, with the same seed,
    cutting each episode into pieces of ``length`` counted steps plus ``context`` more."""
    assert _WORKER is not None, "rollout worker not initialised"
    sim = _WORKER.sims_for(1)[0]
    if source is None:
        space = sim.action_space
        space.seed(seed)
        act: Callable[[np.ndarray], np.ndarray] = lambda obs: space.sample()  # noqa: E731
    else:
        expert = _WORKER.policy(source)
        act = lambda obs: expert.act(obs[None])[0]  # noqa: E731
    pieces: list[Piece] = []
    starts: list[SimState] = []
    observations: list[np.ndarray] = []
    actions: list[np.ndarray] = []

    def cut() -> None:
        for i, start in enumerate(starts):
            first = i * length
            end = min(first + length + context, len(actions))
            pieces.append(Piece(start, np.stack(observations[first:end]), np.stack(actions[first:end]),
                                min(length, len(actions) - first)))  # fmt: skip
        starts.clear()
        observations.clear()
        actions.clear()

    obs = sim.reset(seed=seed)
    for _ in range(steps):
        if len(actions) % length == 0:
            starts.append(sim.snapshot())
        action = act(obs)
        observations.append(obs)
        actions.append(np.asarray(action))
        obs, _, terminated, truncated = sim.step(action)
        if terminated or truncated:
            cut()
            obs = sim.reset()
    if actions:
        cut()
    return pieces


class RolloutPool:
    """One worker process running policies of one environment.

    Args:
        env_id: the environment.
        background: run at a lower CPU priority (for work nobody waits for).
        preload: policies to load now, with a simulator (starting the process and loading them
            took 15 s on busy cores: the first query need not wait for it).
    """

    def __init__(self, env_id: str, *, background: bool = False, preload: Sequence[Path] = ()) -> None:
        self.env_id = env_id
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(env_id, background, os.getpid()),
        )
        started_workers(self._pool, 1)
        if preload:
            self._pool.submit(_preload_in_worker, list(preload))

    def rollouts(
        self, policies: Sequence[Path], starts: Sequence[SimState], horizon: int
    ) -> Future[list[list[Rollout]]]:
        """Start each policy's rollouts of at most ``horizon`` steps from every start: per policy,
        per start (the future raises ``RestoreError`` for a start that does not restore)."""
        return self._pool.submit(_rollouts_in_worker, list(policies), list(starts), horizon)

    def pieces(self, source: Path | None, steps: int, seed: int, length: int, context: int) -> Future[list[Piece]]:
        """Start running ``source`` (a policy file; None: random actions) for ``steps`` steps from
        ``reset(seed)``, as the calibration set was collected, cut into pieces of ``length``
        counted steps and ``context`` steps after them."""
        return self._pool.submit(_pieces_in_worker, source, steps, seed, length, context)

    def close(self) -> None:
        """Stop at once: work still waiting is cancelled, work under way is not waited for."""
        stop_workers(self._pool)
