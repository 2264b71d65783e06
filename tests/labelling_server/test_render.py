"""Clips for people: every state of a segment rendered offscreen, laid out in one JPEG sprite."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from labelling_server.render import RenderPool, clip_key, render_clip, sprite_sheet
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
