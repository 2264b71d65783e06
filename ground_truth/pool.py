"""Ground truth from the oracle's own simulators, computed in worker processes.

Everything that steps a simulator or runs a policy lives here: replaying segments for their true
rewards, expert and random rollouts, and the calibration rollouts. ``GroundTruthPool`` runs it in
``spawn``-started processes (true parallelism on several cores, and no ``fork`` after Zenoh opens)
or, with ``n_workers=0``, inline behind a lock.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Concatenate, ParamSpec, TypeVar

import numpy as np
from threadpoolctl import ThreadpoolController

from common.work import ANONYMOUS, Job, current_job
from experts.loading import Expert, load_expert
from protocol import ErrorCode, ItemError, Segment, SimState
from simulation.segments import discounted_return
from simulation.simulators import (
    ActionOutOfRange,
    ImplausibleState,
    ReplayMismatch,
    RestoreError,
    Rollout,
    Simulator,
    make_simulator,
    replay,
    rollout_batch,
)

log = logging.getLogger(__name__)

P = ParamSpec("P")
R = TypeVar("R")

MAX_BATCHED_SIMS = 32
"""Most simulators one worker steps in lockstep for one policy (bounds its memory)."""

COUNT_EVERY = 100
"""Calibration steps between two updates of the pool's collected-steps count (its progress lines)."""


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
        collected: a shared count (``multiprocessing.Value``) that ``collect`` adds its steps to, as it
            goes, for progress lines (None: none).
    """

    def __init__(
        self,
        env_id: str,
        expert_paths: Sequence[Path],
        checkpoint_paths: Sequence[Path],
        rtol: float,
        atol: float,
        collected: Any = None,
    ) -> None:
        self.env_id = env_id
        self.collected = collected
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
            except (RestoreError, ReplayMismatch, ActionOutOfRange) as error:
                raise ItemError(first_index + i, str(error), error_code(error)) from None
        return rewards

    def expert_rollouts(
        self, expert_index: int, starts: Sequence[SimState], horizon: int, first_index: int = 0
    ) -> list[Rollout]:
        """Rollouts of one expert from each start state, its policy batched across them."""
        expert = self.experts[expert_index]
        return self._rollouts(starts, horizon, expert.act, first_index)

    def random_rollouts(
        self, starts: Sequence[SimState], horizon: int, seed: int, first_index: int = 0
    ) -> list[Rollout]:
        """Rollouts of uniformly random actions from each start state."""
        space = self._sims[0].action_space
        space.seed(seed)
        return self._rollouts(starts, horizon, lambda obs: np.stack([space.sample() for _ in obs]), first_index)

    def _rollouts(self, starts: Sequence[SimState], horizon: int, act: Any, first_index: int) -> list[Rollout]:
        # Batches of at most MAX_BATCHED_SIMS simulators bound the memory a worker holds.
        sims = self.sims(min(len(starts), MAX_BATCHED_SIMS))
        for i, start in enumerate(starts):
            try:
                sims[i % len(sims)].restore(start)
            except RestoreError as error:
                detail = f"start state does not restore: {error}"
                raise ItemError(first_index + i, detail, error_code(error)) from None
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
        for step in range(steps):
            if self.collected is not None and step and step % COUNT_EVERY == 0:
                self._count(COUNT_EVERY)
            action = act(obs)
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated = sim.step(action)
            rewards.append(reward)
            ends.append(terminated or truncated)
            if terminated or truncated:
                obs = sim.reset()
        ends[-1] = True
        if self.collected is not None:
            self._count(steps - (steps - 1) // COUNT_EVERY * COUNT_EVERY)
        return Trajectory(
            source=source,
            observations=np.stack(observations),
            actions=np.stack(actions),
            rewards=np.asarray(rewards),
            episode_ends=np.asarray(ends),
        )

    def _count(self, steps: int) -> None:
        with self.collected.get_lock():
            self.collected.value += steps


def error_code(error: Exception) -> ErrorCode:
    """The error code of a simulation failure: the more precise refusals first."""
    if isinstance(error, ActionOutOfRange):
        return ErrorCode.ACTION_OUT_OF_RANGE
    if isinstance(error, ImplausibleState):
        return ErrorCode.IMPLAUSIBLE_STATE
    return ErrorCode.SEGMENT_DOES_NOT_REPLAY


# --- worker processes --------------------------------------------------------------------------

_WORKER: GroundTruth | None = None

PARENT_POLL_S = 0.5
"""How often a worker checks that the oracle that started it is alive."""


def _init_worker(
    env_id: str,
    expert_paths: list[Path],
    checkpoint_paths: list[Path],
    rtol: float,
    atol: float,
    collected: Any,
    parent: int,
) -> None:
    global _WORKER
    # The pid as the oracle passed it, not getppid() here: a spawned worker imports for seconds first,
    # and an oracle killed meanwhile would leave it re-parented, watching its new parent.
    _exit_with_parent(parent)
    import torch

    torch.set_num_threads(1)  # as fast or faster at these sizes, and leaves cores to other workers
    ThreadpoolController().limit(limits=1)  # numpy's BLAS too: its idle threads would spin on them
    _WORKER = GroundTruth(env_id, expert_paths, checkpoint_paths, rtol, atol, collected)


def _exit_with_parent(parent: int) -> None:
    """Exit when ``parent`` dies, by any signal (``kill -9`` included): a worker holds ~370 MiB and
    would otherwise wait on its task pipe forever. A thread watching ``getppid`` (the worker is
    re-parented when its parent dies) rather than ``PR_SET_PDEATHSIG``, which fires when the
    *thread* that spawned the worker ends: after a restart, that is a pool's short-lived thread."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _call_worker(method: Callable[..., R], args: tuple[Any, ...], kwargs: dict[str, Any]) -> R:
    assert _WORKER is not None, "worker not initialised"
    return method(_WORKER, *args, **kwargs)


class WorkerDied(RuntimeError):
    """Simulation workers died every time they worked on this (``MAX_RETRIES``; the pool heals)."""


MAX_RETRIES = 2
"""Times a task whose worker died is run again on a fresh pool. More than once: a restart under load
takes seconds, and the next kill (a soak kills one a minute) may find the same task. Not forever: a
task that itself crashes workers would break the pool for every asker."""


CHUNK_STEPS = 1000
"""Simulated steps per task, about one long item: work is queued in tasks of this size (at least
one item each), so another asker's small query waits for at most about one task per worker. Each
task costs ~1 ms of inter-process overhead; a 50-step segment replays in ~1-2 ms."""


@dataclass
class _Task:
    """One call of a ``GroundTruth`` method, waiting for a worker."""

    method: Callable[..., Any]
    args: tuple[Any, ...]
    kwargs: dict[str, Any]
    future: Future[Any]
    job: Job | None
    retries: int = 0
    started: bool = False

    @property
    def lane(self) -> str:
        return self.job.asker if self.job is not None else ANONYMOUS


class FairQueue:
    """Tasks waiting for a worker: first in, first out per asker, and the asker served least so far
    (among those with waiting work) goes first.

    An asker with a hundred tasks queued delays another asker's task by at most one of its own
    tasks per worker, not by all of them: a newly arrived asker has been served least, so its task
    is the next to run. Plain round robin by arrival put it behind the busy asker's next task
    (measured: a small query's median wait 0.77 s beside a large asker, 1.6 tasks of 0.47 s). Two
    busy askers alternate. An asker's count is forgotten when its queue empties.
    """

    def __init__(self) -> None:
        self._lanes: OrderedDict[str, deque[_Task]] = OrderedDict()
        self._served: dict[str, int] = {}

    def put(self, task: _Task, *, first: bool = False) -> None:
        lane = self._lanes.setdefault(task.lane, deque())
        self._served.setdefault(task.lane, 0)
        lane.appendleft(task) if first else lane.append(task)

    def take(self) -> _Task | None:
        """The next task: the first of the asker served least (the earliest to arrive among equals)."""
        if not self._lanes:
            return None
        asker = min(self._lanes, key=self._served.__getitem__)  # min keeps the first of equals
        lane = self._lanes[asker]
        task = lane.popleft()
        self._served[asker] += 1
        if not lane:
            del self._lanes[asker], self._served[asker]
        return task

    def __len__(self) -> int:
        return sum(len(lane) for lane in self._lanes.values())

    def __iter__(self) -> Iterator[_Task]:
        return (task for lane in self._lanes.values() for task in lane)


class GroundTruthPool:
    """Runs ``GroundTruth`` methods in worker processes (or inline with ``n_workers=0``), each call
    typed by the method it runs.

    Calls are queued in a ``FairQueue`` (per asker: ``common.work.current_job``) and handed to the
    workers one task per free worker; the queued tasks of a job that has ended are dropped. A worker
    that dies is replaced: the process pool breaks as a whole (``BrokenProcessPool``), so a fresh one
    takes its place, and every task that was running on the broken one is retried there (``MAX_RETRIES``).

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
        self.restarts = 0
        """Times a broken process pool was replaced."""
        self.dropped = 0
        """Queued tasks dropped unrun because their query had ended (refused, failed)."""
        self._collected = multiprocessing.get_context("spawn").Value("q", 0)
        """Calibration steps collected so far, by every worker (shared memory: ``collected_steps``)."""
        self._initargs = (env_id, list(expert_paths), list(checkpoint_paths), rtol, atol, self._collected, os.getpid())
        self._lock = threading.Lock()  # the queue, the running count and the executor
        self._local: GroundTruth | None = None
        self._executor: ProcessPoolExecutor | None = None
        self._queue = FairQueue()
        self._running = 0
        self._closed = False
        if n_workers == 0:
            self._local = GroundTruth(env_id, expert_paths, checkpoint_paths, rtol, atol, self._collected)
        else:
            self._executor = self._new_executor()
        try:
            self.info: EnvInfo = self.submit(GroundTruth.info).result()  # the workers' start: seconds
        except BaseException as error:
            self.close(wait=isinstance(error, Exception))
            raise

    def _new_executor(self) -> ProcessPoolExecutor:
        """A process pool with all its workers starting now: it would start them one at a time,
        as tasks found none idle, and the first queries after a start or a restart would wait for
        a worker's ~3 s start-up (torch, the experts)."""
        executor = ProcessPoolExecutor(
            max_workers=self.n_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=self._initargs,
        )
        for _ in range(self.n_workers):  # submitted together: none is idle yet, so each starts a worker
            executor.submit(os.getpid)
        return executor

    def submit(self, method: Callable[Concatenate[GroundTruth, P], R], *args: P.args, **kwargs: P.kwargs) -> Future[R]:
        """Run a ``GroundTruth`` method (e.g. ``GroundTruth.collect``) in a worker, typed by its signature."""
        future: Future[R] = Future()
        if self._local is not None:
            with self._lock:  # simulators are not thread-safe
                try:
                    future.set_result(method(self._local, *args, **kwargs))
                except BaseException as error:  # handed to the caller through the future, as a pool would
                    future.set_exception(error)
            return future
        with self._lock:
            if self._closed:
                raise RuntimeError("the simulation pool is closed")
            self._queue.put(_Task(method, args, kwargs, future, current_job()))
        self._dispatch()
        return future

    # --- scheduling -----------------------------------------------------------------------------

    def _dispatch(self) -> None:
        """Hand queued tasks to free workers (outside the lock: a done callback may run at once)."""
        while True:
            with self._lock:
                task = self._next_task()
                if task is None:
                    return
                self._running += 1
                executor = self._executor
            assert executor is not None
            inner: Future[Any]
            try:
                inner = executor.submit(_call_worker, task.method, task.args, task.kwargs)
            except (BrokenProcessPool, RuntimeError) as error:  # broken, or shut down by a restart
                inner = Future()
                inner.set_exception(BrokenProcessPool(str(error)))
            inner.add_done_callback(functools.partial(self._finished, task, executor))

    def _next_task(self) -> _Task | None:
        """The next task to run, if a worker is free (called with the lock held)."""
        while self._running < self.n_workers:
            task = self._queue.take()
            if task is None:
                return None
            if task.job is not None and task.job.ended:  # its query is done with: nobody waits for it
                task.future.cancel()
                self.dropped += 1
                continue
            if not task.started:
                if not task.future.set_running_or_notify_cancel():
                    continue  # the caller cancelled it
                task.started = True
            return task
        return None

    def _finished(self, task: _Task, executor: ProcessPoolExecutor, done: Future[Any]) -> None:
        error = done.exception()
        if isinstance(error, BrokenProcessPool):
            self._replace(executor)
            if task.retries < MAX_RETRIES and not (task.job is not None and task.job.ended):
                task.retries += 1
                with self._lock:
                    self._running -= 1
                    self._queue.put(task, first=True)
                self._dispatch()
                return
            error = WorkerDied(
                f"simulation workers died {MAX_RETRIES + 1} times while working on this; the pool was replaced"
            )
        with self._lock:
            self._running -= 1
        if error is not None:
            task.future.set_exception(error)
        else:
            task.future.set_result(done.result())
        self._dispatch()

    def _replace(self, broken: ProcessPoolExecutor) -> None:
        """Replace the executor ``broken`` (once, however many of its tasks report it)."""
        with self._lock:
            if self._executor is not broken or self._closed:
                return
            self._executor = self._new_executor()
            self.restarts += 1
        log.warning("a simulation worker died: the pool was replaced (restart %d)", self.restarts)
        broken.shutdown(wait=False, cancel_futures=True)

    def queued(self) -> int:
        """Tasks waiting for a worker (those of ended jobs too, until a worker frees up and drops them)."""
        with self._lock:
            return len(self._queue)

    def alive_workers(self) -> int:
        """Worker processes running now (fewer than ``n_workers`` while a replacement starts up)."""
        if self._executor is None:
            return 0
        processes = getattr(self._executor, "_processes", None) or {}  # the executor's own table
        return sum(1 for process in list(processes.values()) if process.is_alive())

    # --- the calls ------------------------------------------------------------------------------

    def expert_rollouts(
        self, expert_index: int, starts: Sequence[SimState], horizon: int
    ) -> Callable[[], list[Rollout]]:
        """Start one expert's rollouts from every start state (in tasks of about ``CHUNK_STEPS``);
        call the result to wait for them."""
        per_task = _starts_per_task(horizon)
        futures = [
            self.submit(GroundTruth.expert_rollouts, expert_index, list(starts[a:b]), horizon, a)
            for a, b in _chunks(len(starts), per_task)
        ]
        return _gather(futures)

    def collected_steps(self) -> int:
        """Calibration steps collected so far (by ``collect``, all workers together; a retried task's twice)."""
        return int(self._collected.value)

    def collect(self, policy_path: Path | None, steps: int, seed: int) -> Future[Trajectory]:
        """Start collecting a calibration policy's steps (random actions for None)."""
        return self.submit(GroundTruth.collect, policy_path, steps, seed)

    def replay_segments(self, segments: Sequence[Segment]) -> Callable[[], list[np.ndarray]]:
        """Start replaying every segment (in tasks of about ``CHUNK_STEPS``, spread over the
        workers); call the result to wait for the true rewards ``(T,)`` of each.

        The returned function raises ``ItemError`` for the first segment that does not replay.
        """
        total = sum(len(s) for s in segments)
        # A small query is one task: split over the workers it would wait for a free worker once
        # per part, each time behind another asker's task (measured: p99 1.9 s instead of ~0.5 s
        # beside a large asker); its own work is milliseconds either way.
        budget = total if total <= CHUNK_STEPS else min(CHUNK_STEPS, -(-total // max(1, self.n_workers)))
        futures = [
            self.submit(GroundTruth.replay_segments, list(segments[a:b]), a) for a, b in _step_chunks(segments, budget)
        ]
        return _gather(futures)

    def best_expert_rollouts(
        self, starts: Sequence[SimState], horizons: Sequence[int], gamma: float
    ) -> Callable[[], list[Rollout]]:
        """Start every expert's rollouts (experts in parallel); call the result to wait for, per start,
        the rollout of at most ``horizons[i]`` steps with the highest discounted return."""
        longest = max(horizons)
        waits = [self.expert_rollouts(e, starts, longest) for e in range(len(self.info.expert_names))]

        def best() -> list[Rollout]:
            candidates = [[r.truncated(h) for r, h in zip(wait(), horizons, strict=True)] for wait in waits]
            return [
                max((rollouts[i] for rollouts in candidates), key=lambda r: discounted_return(r.rewards, gamma))
                for i in range(len(starts))
            ]

        return best

    def start_random_rollouts(self, starts: Sequence[SimState], horizon: int, seed: int) -> Callable[[], list[Rollout]]:
        """Start random behaviour from each start state (one seed per task: ``seed + first index``)."""
        per_task = _starts_per_task(horizon)
        futures = [
            self.submit(GroundTruth.random_rollouts, list(starts[a:b]), horizon, seed + a, a)
            for a, b in _chunks(len(starts), per_task)
        ]
        return _gather(futures)

    def random_rollouts(self, starts: Sequence[SimState], horizon: int, seed: int) -> list[Rollout]:
        return self.start_random_rollouts(starts, horizon, seed)()

    def close(self, wait: bool = True) -> None:
        """Stop the workers once the tasks they run now are done, or (``wait`` False: a startup interrupted by a
        signal, whose results nobody wants) at once: a calibration task is one policy's steps, up to minutes."""
        with self._lock:
            self._closed = True
            executor = self._executor
        if executor is None:
            return
        if not wait:
            for process in list((getattr(executor, "_processes", None) or {}).values()):  # the executor's own table
                process.terminate()
        executor.shutdown(wait=True, cancel_futures=True)


def _gather(futures: Sequence[Future[list[R]]]) -> Callable[[], list[R]]:
    """Wait for every future, in order, and concatenate their lists (the first error is raised)."""

    def wait() -> list[R]:
        return [item for future in futures for item in future.result()]

    return wait


def _starts_per_task(horizon: int) -> int:
    """Rollouts of ``horizon`` steps in one task: about ``CHUNK_STEPS`` steps, at least one, at most
    one batch of simulators."""
    return max(1, min(MAX_BATCHED_SIMS, CHUNK_STEPS // max(horizon, 1)))


def _chunks(n: int, size: int) -> list[tuple[int, int]]:
    return [(a, min(a + size, n)) for a in range(0, n, size)]


def _step_chunks(segments: Sequence[Segment], budget: int) -> list[tuple[int, int]]:
    """Consecutive ranges of segments of about ``budget`` steps each (at least one segment)."""
    bounds, steps, first = [], 0, 0
    for i, segment in enumerate(segments):
        steps += len(segment)
        if steps >= budget:
            bounds.append((first, i + 1))
            first, steps = i + 1, 0
    if first < len(segments):
        bounds.append((first, len(segments)))
    return bounds
