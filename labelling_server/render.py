"""Frames of behaviour for people to judge, rendered in worker processes and cached.

A clip is rendered by restoring its start state in a simulator made with ``render_size``,
replaying its actions and rendering every state (``len(actions) + 1`` frames). Software rendering
costs 40-130 ms a frame here, so it runs in ``spawn``-started processes, never on the threads that
take queries or serve pages. A clip travels to the page as one JPEG sprite sheet (frames in rows of
``columns``) that the page plays on a canvas: one request per clip, and any frame can be shown.
"""

from __future__ import annotations

import hashlib
import io
import multiprocessing
import threading
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from PIL import Image

from protocol import SimState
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


def render_clip(sim: Simulator, start: SimState, actions: np.ndarray) -> list[np.ndarray]:
    """Frames of ``start`` and of each state after an action (fewer if the episode ends)."""
    sim.restore(start)
    frames = [sim.render()]
    for action in actions:
        _, _, terminated, truncated = sim.step(action)
        frames.append(sim.render())
        if terminated or truncated:
            break
    return frames


def clip_key(start: SimState, actions: np.ndarray) -> str:
    """A content hash of a clip (start state and actions): the cache key and the media URL."""
    digest = hashlib.sha1()
    for name in ("backend", "elapsed_steps", "path_length", "reset_seed"):
        digest.update(f"{name}={getattr(start, name)};".encode())
    for name in ("physics", "prev_obs", "task", "action_history"):
        value = getattr(start, name)
        if value is not None:
            digest.update(name.encode() + np.ascontiguousarray(value).tobytes())
    digest.update(str(actions.dtype).encode() + str(actions.shape).encode())
    digest.update(np.ascontiguousarray(actions).tobytes())
    return digest.hexdigest()[:24]


_SIM: Simulator | None = None


def _init_worker(env_id: str, render_size: int) -> None:
    global _SIM
    _SIM = make_simulator(env_id, render_size=render_size)


def _render_in_worker(start: SimState, actions: np.ndarray) -> Sprite:
    assert _SIM is not None, "render worker not initialised"
    return sprite_sheet(render_clip(_SIM, start, actions))


class RenderPool:
    """Renders clips of one environment in worker processes, with an LRU cache of results.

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
            initargs=(env_id, render_size),
        )
        self._cache: OrderedDict[str, Future[Sprite]] = OrderedDict()
        self._cache_size = cache_size
        # What each clip is (small), kept far longer than its frames: an evicted clip re-renders.
        self._specs: OrderedDict[str, tuple[SimState, np.ndarray]] = OrderedDict()
        self._lock = threading.Lock()
        self.rendered = 0

    def clip(self, start: SimState, actions: np.ndarray) -> str:
        """Start rendering a clip (unless cached) and return its key."""
        key = clip_key(start, actions)
        with self._lock:
            self._specs[key] = (start, actions)
            self._specs.move_to_end(key)
            while len(self._specs) > 16 * self._cache_size:
                self._specs.popitem(last=False)
            self._render(key)
        return key

    def get(self, key: str) -> Future[Sprite] | None:
        """The rendering of a clip started with ``clip`` (re-rendered if evicted; None: unknown)."""
        with self._lock:
            if key not in self._specs:
                return None
            return self._render(key)

    def _render(self, key: str) -> Future[Sprite]:
        future = self._cache.get(key)
        if future is not None:
            self._cache.move_to_end(key)
            return future
        future = self._pool.submit(_render_in_worker, *self._specs[key])
        self._cache[key] = future
        self.rendered += 1
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return future

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop rendering: clips waiting are cancelled, and a clip being rendered is not waited for
        (a 50-step MuJoCo clip took 10 s on busy cores, longer than a server may take to stop)."""
        processes = list(getattr(self._pool, "_processes", {}).values())  # the executor has no terminate()
        self._pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.join(timeout=0.5)
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=timeout_s)
