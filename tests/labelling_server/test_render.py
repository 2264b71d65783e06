"""Clips for people: every state of a segment rendered offscreen, laid out in one JPEG sprite."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from labelling_server.render import RenderPool, clip_key, render_clip, sprite_sheet, steps_per_second
from simulation.segments import random_segments
from simulation.simulators import make_simulator
from tests.support import TEST_ENV


@pytest.mark.parametrize("env_id", [TEST_ENV, "merge-v0", "sweep-into-v3"])
def test_a_clip_has_a_frame_per_state(env_id: str) -> None:
    segment = random_segments(env_id, 1, 4, seed=3)[0]
    sim = make_simulator(env_id, render_size=48)
    try:
        frames = render_clip(sim, segment.start, segment.actions)
    finally:
        sim.close()
    assert len(frames) == len(segment) + 1
    assert all(f.dtype == np.uint8 and f.ndim == 3 and f.shape == frames[0].shape for f in frames)
    assert frames[0].std() > 0, "a picture, not a blank frame"
    if env_id != "merge-v0":  # highway-env draws frames of its own size
        assert frames[0].shape[:2] == (48, 48)


def test_the_sprite_sheet_lays_frames_out_in_rows() -> None:
    frames = [np.full((30, 1000, 3), i * 20, dtype=np.uint8) for i in range(5)]
    sprite = sprite_sheet(frames)
    assert (sprite.frames, sprite.frame_width, sprite.frame_height, sprite.columns) == (5, 1000, 30, 2)
    image = np.asarray(Image.open(io.BytesIO(sprite.jpeg)))
    assert image.shape == (3 * 30, 2 * 1000, 3)
    assert abs(int(image[45, 1500, 0]) - 60) < 8, "frame 3 is at row 1, column 1"


def test_the_pool_renders_once_per_clip_and_keys_by_content() -> None:
    segment = random_segments(TEST_ENV, 1, 3, seed=5)[0]
    pool = RenderPool(TEST_ENV, render_size=32, n_workers=1, cache_size=1)
    try:
        key = pool.clip(segment.start, segment.actions)
        assert pool.clip(segment.start, segment.actions) == key and pool.rendered == 1
        future = pool.get(key)
        assert future is not None and future.result(timeout=120).frames == len(segment) + 1
        other = pool.clip(segment.start, segment.actions[:1])
        assert other != key and clip_key(segment.start, segment.actions[:1]) == other
        again = pool.get(key)  # evicted by the other clip (cache of one): rendered again
        assert again is not None and again.result(timeout=120).frames == len(segment) + 1
        assert pool.rendered == 3 and pool.get("unknown") is None
    finally:
        pool.close()


def test_a_clip_may_leave_out_its_first_frames() -> None:
    segment = random_segments(TEST_ENV, 1, 6, seed=7)[0]
    sim = make_simulator(TEST_ENV, render_size=32)
    try:
        whole = render_clip(sim, segment.start, segment.actions)
        stretch = render_clip(sim, segment.start, segment.actions, skip=4)
    finally:
        sim.close()
    assert len(stretch) == len(whole) - 4
    assert all(np.array_equal(a, b) for a, b in zip(stretch, whole[4:], strict=True)), "the same frames, stepped to"
    assert clip_key(segment.start, segment.actions, 4) != clip_key(segment.start, segment.actions)


@pytest.mark.parametrize(
    ("env_id", "steps"),
    [(TEST_ENV, 125.0), ("HalfCheetah-v5", 20.0), ("highway-fast-v0", 1.0), ("sweep-into-v3", 80.0)],
)
def test_real_time_is_the_environments_own(env_id: str, steps: float) -> None:
    sim = make_simulator(env_id)
    try:
        assert steps_per_second(env_id, sim.env) == pytest.approx(steps)
    finally:
        sim.close()


def test_clips_asked_for_now_go_before_background_ones() -> None:
    segment = random_segments(TEST_ENV, 1, 4, seed=9)[0]
    pool = RenderPool(TEST_ENV, render_size=32, n_workers=1)
    try:
        first = pool.clip(segment.start, segment.actions[:1])  # the worker takes it at once
        later = pool.clip(segment.start, segment.actions[:2], background=True)
        last = pool.clip(segment.start, segment.actions[:3], background=True)
        now = pool.clip(segment.start, segment.actions[:4])
        assert pool.waiting() == [now, later, last]
        asked = pool.get(last)  # a page waits for it: it goes up front, behind what was there
        assert pool.waiting() == [now, last, later]
        assert asked is not None and asked.result(timeout=120).frames == 4
        for key, frames in [(first, 2), (now, 5), (later, 3)]:
            future = pool.get(key)
            assert future is not None and future.result(timeout=120).frames == frames
        assert pool.waiting() == []
    finally:
        pool.close()
