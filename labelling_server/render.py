"""Frames of behaviour for people to judge, rendered in worker processes and cached.

A clip is rendered by restoring its start state in a simulator made with ``render_size``,
replaying its actions and rendering every state (``len(actions) + 1`` frames, less the first
``skip``: a clip may show a stretch from the middle of a segment). Software rendering
costs 40-130 ms a frame here, so it runs in ``spawn``-started processes, never on the threads that
take queries or serve pages. A clip travels to the page as one JPEG sprite sheet (frames in rows of
``columns``) that the page plays on a canvas: one request per clip, and any frame can be shown.
"""

from __future__ import annotations

import functools
import hashlib
import io
import multiprocessing
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from PIL import Image

from protocol import Backend, SimState
from simulation.registry import spec_of
from simulation.simulators import Simulator, make_simulator

SPRITE_MAX_WIDTH = 2400
"""Widest sprite sheet in pixels (JPEG allows 65 535; browsers decode this size quickly)."""
JPEG_QUALITY = 80


@dataclass(frozen=True)
class Sprite:
    """A clip as one JPEG: frame ``i`` is at column ``i % columns``, row ``i // columns``."""

    jpeg: bytes
    frames: int
    frame_width: int
    frame_height: int
    columns: int

    def geometry(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "frame_width": self.frame_width,
            "frame_height": self.frame_height,
            "columns": self.columns,
        }


def sprite_sheet(frames: Sequence[np.ndarray]) -> Sprite:
    """Lay ``(H, W, 3)`` uint8 frames out in rows and encode them as one JPEG."""
    height, width = frames[0].shape[:2]
    columns = max(1, min(len(frames), SPRITE_MAX_WIDTH // width))
    rows = -(-len(frames) // columns)
    sheet = np.zeros((rows * height, columns * width, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, columns)
        sheet[r * height : (r + 1) * height, c * width : (c + 1) * width] = frame[..., :3]
    return Sprite(jpeg(sheet), len(frames), width, height, columns)


def jpeg(image: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=JPEG_QUALITY)
    return buffer.getvalue()


def render_clip(sim: Simulator, start: SimState, actions: np.ndarray, skip: int = 0) -> list[np.ndarray]:
    """Frames of ``start`` and of each state after an action (fewer if the episode ends), less the
    first ``skip`` (stepped through, not rendered)."""
    sim.restore(start)
    frames = [sim.render()] if skip == 0 else []
    for i, action in enumerate(actions):
        _, _, terminated, truncated = sim.step(action)
        if i + 1 >= skip:
            frames.append(sim.render())
        if terminated or truncated:
            break
    if not frames:  # the episode ended before the stretch began: its last state
        frames.append(sim.render())
    return frames


def steps_per_second(env_id: str, env: object) -> float:
    """The environment's real time: the steps it takes per simulated second.

    MuJoCo and Meta-World: ``1 / env.unwrapped.dt`` (Hopper 125, HalfCheetah 20, sweep-into 80);
    highway-env: its ``policy_frequency`` (1 decision a second in highway-fast-v0); otherwise the
    ``render_fps`` of its metadata, else 30.

    Args:
        env_id: the environment (``simulation.registry``).
        env: one made of it (``Simulator.env``).
    """
    unwrapped = getattr(env, "unwrapped", env)
    if spec_of(env_id).backend is Backend.HIGHWAY:
        frequency = getattr(unwrapped, "config", {}).get("policy_frequency")
        if frequency:
            return float(frequency)
    dt = getattr(unwrapped, "dt", None)
    if isinstance(dt, int | float) and dt > 0:
        return 1.0 / float(dt)
    fps = getattr(unwrapped, "metadata", {}).get("render_fps")
    return float(fps) if isinstance(fps, int | float) and fps > 0 else 30.0


def clip_key(start: SimState, actions: np.ndarray, skip: int = 0) -> str:
    """A content hash of a clip (start state, actions, frames skipped): the cache key and the media URL."""
    digest = hashlib.sha1()
    if skip:
        digest.update(f"skip={skip};".encode())
    for name in ("backend", "elapsed_steps", "path_length", "reset_seed"):
        digest.update(f"{name}={getattr(start, name)};".encode())
    for name in ("physics", "prev_obs", "task", "action_history"):
        value = getattr(start, name)
        if value is not None:
            digest.update(name.encode() + np.ascontiguousarray(value).tobytes())
    digest.update(str(actions.dtype).encode() + str(actions.shape).encode())
    digest.update(np.ascontiguousarray(actions).tobytes())
    return digest.hexdigest()[:24]


PARENT_POLL_S = 0.5
"""How often a worker checks that the server that started it is alive."""


WORKER_START_S = 300.0
"""Longest wait for a worker process to start (import, then its initializer) before the server goes on."""


def started_workers(pool: ProcessPoolExecutor, n_workers: int) -> None:
    """Start every worker of ``pool`` now and wait until each has run its initializer (its parent
    watch among it). A worker started on demand imports for seconds while the server already
    serves; a server killed then would leave it importing past its death."""
    for ready in [pool.submit(os.getpid) for _ in range(n_workers)]:  # together: none idle, each starts one
        ready.result(timeout=WORKER_START_S)


def stop_workers(pool: ProcessPoolExecutor, timeout_s: float = 5.0) -> None:
    """Stop ``pool`` at once: work still waiting is cancelled, a worker still busy after half a
    second is terminated (the executor has no ``terminate``; a clip or a run can take many seconds)."""
    processes = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.join(timeout=0.5)
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=timeout_s)


def exit_with_parent(parent: int) -> None:
    """Exit this worker process when the server that started it (``parent``, its pid as the server
    passed it) dies, ``kill -9`` included: a worker busy with a clip or a run would otherwise go on
    for seconds to minutes (a thread watching ``getppid``, as the world's workers do). The pid comes
    from the server, not from ``getppid`` here: a spawned worker imports for seconds before this
    runs, and if the server died meanwhile, ``getppid`` would already name its new parent."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


_SIM: Simulator | None = None


def _init_worker(env_id: str, render_size: int, parent: int) -> None:
    global _SIM
    exit_with_parent(parent)
    _SIM = make_simulator(env_id, render_size=render_size)


def _render_in_worker(start: SimState, actions: np.ndarray, skip: int) -> Sprite:
    assert _SIM is not None, "render worker not initialised"
    return sprite_sheet(render_clip(_SIM, start, actions, skip))


class RenderPool:
    """Renders clips of one environment in worker processes, with an LRU cache of results.

    Clips wait in two lanes: what an item shows first (its segments, the behaviours to choose
    among) and, behind it, what may come later (clips of cluster members, ``background``). A
    background clip that a page asks for (``get``) moves to the front lane. The workers get one
    clip each at a time, so that a clip asked for now never waits behind a queue already handed over.

    Start it before opening a Zenoh session (no ``fork`` after Zenoh opens; these are spawned anyway).

    Args:
        env_id: the environment.
        render_size: frame height (and width but for highway-env) in pixels.
        n_workers: rendering processes.
        cache_size: clips kept (a 50-step MuJoCo clip at 240 px is about 0.5 MB).
    """

    def __init__(self, env_id: str, render_size: int = 240, n_workers: int = 1, cache_size: int = 256) -> None:
        self.env_id = env_id
        self._pool = ProcessPoolExecutor(
            max_workers=n_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(env_id, render_size, os.getpid()),
        )
        started_workers(self._pool, n_workers)
        self._n_workers = n_workers
        self._cache: OrderedDict[str, Future[Sprite]] = OrderedDict()
        self._cache_size = cache_size
        # What each clip is (small), kept far longer than its frames: an evicted clip re-renders.
        self._specs: OrderedDict[str, tuple[SimState, np.ndarray, int]] = OrderedDict()
        # Clips waiting for a worker, by lane: what an item shows first, and what may come later.
        self._front: OrderedDict[str, tuple[Future[Sprite], tuple[SimState, np.ndarray, int]]] = OrderedDict()
        self._back: OrderedDict[str, tuple[Future[Sprite], tuple[SimState, np.ndarray, int]]] = OrderedDict()
        self._in_flight = 0
        self._closed = False
        self._lock = threading.Lock()
        self.rendered = 0

    def clip(self, start: SimState, actions: np.ndarray, skip: int = 0, *, background: bool = False) -> str:
        """Start rendering a clip (unless cached) and return its key; ``skip``: frames left out at its
        start; ``background``: behind every clip not so marked."""
        key = clip_key(start, actions, skip)
        with self._lock:
            self._specs[key] = (start, actions, skip)
            self._specs.move_to_end(key)
            while len(self._specs) > 16 * self._cache_size:
                self._specs.popitem(last=False)
            self._render(key, background)
            self._dispatch()
        return key

    def get(self, key: str) -> Future[Sprite] | None:
        """The rendering of a clip started with ``clip`` (re-rendered if evicted; None: unknown)."""
        with self._lock:
            if key not in self._specs:
                return None
            future = self._render(key, background=False)
            if key in self._back:  # somebody waits for it now
                self._front[key] = self._back.pop(key)
            self._dispatch()
            return future

    def waiting(self) -> list[str]:
        """The clips waiting for a worker, in the order they will go."""
        with self._lock:
            return [*self._front, *self._back]

    def _render(self, key: str, background: bool) -> Future[Sprite]:
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            return cached
        future: Future[Sprite] = Future()
        (self._back if background else self._front)[key] = (future, self._specs[key])
        self._cache[key] = future
        self.rendered += 1
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return future

    def _dispatch(self) -> None:
        """Hand waiting clips to idle workers, front lane first (the caller holds the lock)."""
        while self._in_flight < self._n_workers and not self._closed and (self._front or self._back):
            _, (future, spec) = (self._front or self._back).popitem(last=False)
            if not future.set_running_or_notify_cancel():
                continue
            try:
                work = self._pool.submit(_render_in_worker, *spec)
            except Exception as error:  # a broken pool: the page hears why
                future.set_exception(error)
                continue
            self._in_flight += 1
            work.add_done_callback(functools.partial(self._finished, future))

    def _finished(self, future: Future[Sprite], work: Future[Sprite]) -> None:
        error = None if work.cancelled() else work.exception()
        if work.cancelled():
            future.set_exception(RuntimeError("rendering was cancelled: the server is stopping"))
        elif error is not None:
            future.set_exception(error)
        else:
            future.set_result(work.result())
        with self._lock:
            self._in_flight -= 1
            self._dispatch()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop rendering: clips waiting are cancelled, and a clip being rendered is not waited for
        (a 50-step MuJoCo clip took 10 s on busy cores, longer than a server may take to stop)."""
        with self._lock:
            self._closed = True
            waiting = [future for future, _ in (*self._front.values(), *self._back.values())]
            self._front.clear()
            self._back.clear()
        for future in waiting:
            future.cancel()
        stop_workers(self._pool, timeout_s)
