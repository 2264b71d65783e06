"""Ground truth from the oracle's own simulators, computed in worker processes.

Everything that steps a simulator or runs a policy lives here: replaying segments for their true
rewards, expert and random rollouts, and the calibration rollouts. ``GroundTruthPool`` runs it in
``spawn``-started processes (true parallelism on several cores, and no ``fork`` after Zenoh opens)
or, with ``n_workers=0``, inline behind a lock.
"""

from __future__ import annotations

import itertools
import multiprocessing
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Concatenate, ParamSpec, TypeVar

import numpy as np
from threadpoolctl import ThreadpoolController

from experts.loading import Expert, load_expert
from protocol import ItemError, Segment, SimState
from simulation.segments import discounted_return
from simulation.simulators import (
    ReplayMismatch,
    RestoreError,
    Rollout,
    Simulator,
    make_simulator,
    replay,
    rollout_batch,
)

P = ParamSpec("P")
R = TypeVar("R")

MAX_BATCHED_SIMS = 32
"""Most simulators one worker steps in lockstep for one policy (bounds its memory)."""


@dataclass(frozen=True)
class EnvInfo:
    """What the main process needs to know of the environment and experts, without loading them."""

    env_id: str
    obs_shape: tuple[int, ...]
    discrete: bool
    action_shape: tuple[int, ...]
    action_low: np.ndarray | None
    action_high: np.ndarray | None
    expert_names: tuple[str, ...]
    expert_gammas: tuple[float, ...]
    expert_algorithms: tuple[str, ...]


@dataclass(frozen=True)
class Trajectory:
    """Steps of one policy over several episodes, for the calibration set.

    Attributes:
        observations: ``(N, *obs_shape)`` float64; actions ``(N, ...)``; rewards ``(N,)`` float64.
        episode_ends: ``(N,)`` bool, True on the last step of an episode (terminated or truncated).
    """

    source: str
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    episode_ends: np.ndarray


class GroundTruth:
    """Simulators and experts of one process.

    Args:
        env_id: the environment.
        expert_paths: expert checkpoints, loaded now.
        checkpoint_paths: further checkpoints, loaded only to collect calibration data.
        rtol, atol: tolerance of the observation check during replay.
    """

    def __init__(
        self, env_id: str, expert_paths: Sequence[Path], checkpoint_paths: Sequence[Path], rtol: float, atol: float
    ) -> None:
        self.env_id = env_id
        self._sims: list[Simulator] = [make_simulator(env_id)]
        self.experts: list[Expert] = [load_expert(path) for path in expert_paths]
        self.checkpoint_paths = list(checkpoint_paths)
        self.rtol, self.atol = rtol, atol

    def sims(self, n: int) -> list[Simulator]:
        """``n`` simulators of this process, made on first need and reused."""
        while len(self._sims) < n:
            self._sims.append(make_simulator(self.env_id))
        return self._sims[:n]

    def info(self) -> EnvInfo:
        import gymnasium as gym

        sim = self._sims[0]
        space = sim.action_space
        discrete = isinstance(space, gym.spaces.Discrete)
        return EnvInfo(
            env_id=self.env_id,
            obs_shape=tuple(sim.observation_space.shape or ()),
            discrete=discrete,
            action_shape=() if discrete else tuple(space.shape or ()),
            action_low=None if discrete else np.asarray(space.low, dtype=np.float64),  # type: ignore[attr-defined]
            action_high=None if discrete else np.asarray(space.high, dtype=np.float64),  # type: ignore[attr-defined]
            expert_names=tuple(e.name for e in self.experts),
            expert_gammas=tuple(e.gamma for e in self.experts),
            expert_algorithms=tuple(e.algorithm for e in self.experts),
        )

    def replay_segments(self, segments: Sequence[Segment], first_index: int = 0) -> list[np.ndarray]:
        """True rewards ``(T,)`` of each segment, after checking that it replays.

        Raises:
            ItemError: a segment does not restore or replay (index counted from ``first_index``).
        """
        sim = self._sims[0]
        rewards = []
        for i, segment in enumerate(segments):
            try:
                rewards.append(replay(sim, segment, rtol=self.rtol, atol=self.atol))
            except (RestoreError, ReplayMismatch) as error:
                raise ItemError(first_index + i, str(error)) from None
        return rewards

    def expert_rollouts(self, expert_index: int, starts: Sequence[SimState], horizon: int) -> list[Rollout]:
        """Rollouts of one expert from each start state, its policy batched across them."""
        expert = self.experts[expert_index]
        return self._rollouts(starts, horizon, expert.act)

    def random_rollouts(self, starts: Sequence[SimState], horizon: int, seed: int) -> list[Rollout]:
        """Rollouts of uniformly random actions from each start state."""
        space = self._sims[0].action_space
        space.seed(seed)
        return self._rollouts(starts, horizon, lambda obs: np.stack([space.sample() for _ in obs]))

    def _rollouts(self, starts: Sequence[SimState], horizon: int, act: Any) -> list[Rollout]:
        # Batches of at most MAX_BATCHED_SIMS simulators bound the memory a worker holds.
        sims = self.sims(min(len(starts), MAX_BATCHED_SIMS))
        for i, start in enumerate(starts):
            try:
                sims[i % len(sims)].restore(start)
            except RestoreError as error:
                raise ItemError(i, f"start state does not restore: {error}") from None
        rollouts: list[Rollout] = []
        for first in range(0, len(starts), len(sims)):
            batch = list(starts[first : first + len(sims)])
            rollouts.extend(rollout_batch(sims[: len(batch)], batch, horizon, act))
        return rollouts

    def collect(self, policy_path: Path | None, steps: int, seed: int) -> Trajectory:
        """Run a checkpoint (or random actions, when ``policy_path`` is None) for ``steps`` steps."""
        sim = self._sims[0]
        if policy_path is None:
            source, space = "random", sim.action_space
            space.seed(seed)
            act = lambda obs: space.sample()  # noqa: E731
        else:
            expert = next((e for e in self.experts if e.path == policy_path), None) or load_expert(policy_path)
            source = expert.name
            act = lambda obs: expert.act(obs[None])[0]  # noqa: E731
        obs = sim.reset(seed=seed)
        observations, actions, rewards, ends = [], [], [], []
        for _ in range(steps):
            action = act(obs)
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated = sim.step(action)
            rewards.append(reward)
            ends.append(terminated or truncated)
            if terminated or truncated:
                obs = sim.reset()
        ends[-1] = True
        return Trajectory(
            source=source,
            observations=np.stack(observations),
            actions=np.stack(actions),
            rewards=np.asarray(rewards),
            episode_ends=np.asarray(ends),
        )


# --- worker processes --------------------------------------------------------------------------

_WORKER: GroundTruth | None = None


def _init_worker(env_id: str, expert_paths: list[Path], checkpoint_paths: list[Path], rtol: float, atol: float) -> None:
    global _WORKER
    import torch

    torch.set_num_threads(1)  # as fast or faster at these sizes, and leaves cores to other workers
    ThreadpoolController().limit(limits=1)  # numpy's BLAS too: its idle threads would spin on them
    _WORKER = GroundTruth(env_id, expert_paths, checkpoint_paths, rtol, atol)


def _call_worker(method: Callable[..., R], args: tuple[Any, ...], kwargs: dict[str, Any]) -> R:
    assert _WORKER is not None, "worker not initialised"
    return method(_WORKER, *args, **kwargs)


class GroundTruthPool:
    """Runs ``GroundTruth`` methods in worker processes (or inline with ``n_workers=0``), each call
    typed by the method it runs.

    Start it before opening a Zenoh session. Calls return futures.
    """

    def __init__(
        self,
        env_id: str,
        expert_paths: Sequence[Path],
        checkpoint_paths: Sequence[Path],
        *,
        n_workers: int,
        rtol: float,
        atol: float,
    ) -> None:
        self.n_workers = n_workers
        self._lock = threading.Lock()
        self._local: GroundTruth | None = None
        self._pool: ProcessPoolExecutor | None = None
        if n_workers == 0:
            self._local = GroundTruth(env_id, expert_paths, checkpoint_paths, rtol, atol)
        else:
            self._pool = ProcessPoolExecutor(
                max_workers=n_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(env_id, list(expert_paths), list(checkpoint_paths), rtol, atol),
            )
        self.info: EnvInfo = self.submit(GroundTruth.info).result()

    def submit(self, method: Callable[Concatenate[GroundTruth, P], R], *args: P.args, **kwargs: P.kwargs) -> Future[R]:
        """Run a ``GroundTruth`` method (e.g. ``GroundTruth.collect``) in a worker, typed by its signature."""
        if self._pool is not None:
            return self._pool.submit(_call_worker, method, args, kwargs)
        future: Future[R] = Future()
        assert self._local is not None
        with self._lock:  # simulators are not thread-safe
            try:
                future.set_result(method(self._local, *args, **kwargs))
            except BaseException as error:  # handed to the caller through the future, as a pool would
                future.set_exception(error)
        return future

    def expert_rollouts(self, expert_index: int, starts: Sequence[SimState], horizon: int) -> Future[list[Rollout]]:
        """Start one expert's rollouts from every start state."""
        return self.submit(GroundTruth.expert_rollouts, expert_index, list(starts), horizon)

    def collect(self, policy_path: Path | None, steps: int, seed: int) -> Future[Trajectory]:
        """Start collecting a calibration policy's steps (random actions for None)."""
        return self.submit(GroundTruth.collect, policy_path, steps, seed)

    def replay_segments(self, segments: Sequence[Segment]) -> Callable[[], list[np.ndarray]]:
        """Start replaying every segment (the batch split across workers); call the result to wait
        for the true rewards ``(T,)`` of each.

        The returned function raises ``ItemError`` for the first segment that does not replay.
        """
        chunks = _split(len(segments), max(1, self.n_workers))
        futures = [self.submit(GroundTruth.replay_segments, list(segments[a:b]), a) for a, b in chunks]
        return lambda: [rewards for future in futures for rewards in future.result()]

    def best_expert_rollouts(
        self, starts: Sequence[SimState], horizons: Sequence[int], gamma: float
    ) -> Callable[[], list[Rollout]]:
        """Start every expert's rollouts (experts in parallel); call the result to wait for, per start,
        the rollout of at most ``horizons[i]`` steps with the highest discounted return."""
        longest = max(horizons)
        futures = [self.expert_rollouts(e, starts, longest) for e in range(len(self.info.expert_names))]

        def best() -> list[Rollout]:
            candidates = [[r.truncated(h) for r, h in zip(f.result(), horizons, strict=True)] for f in futures]
            return [
                max((rollouts[i] for rollouts in candidates), key=lambda r: discounted_return(r.rewards, gamma))
                for i in range(len(starts))
            ]

        return best

    def random_rollouts(self, starts: Sequence[SimState], horizon: int, seed: int) -> list[Rollout]:
        return self.submit(GroundTruth.random_rollouts, list(starts), horizon, seed).result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    bounds = np.linspace(0, n, min(parts, n) + 1).astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds) if b > a]
