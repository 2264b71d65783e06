"""The camera follows the body a MuJoCo environment's camera config tracks: gymnasium's free camera
stayed over the origin, so a Hopper a few metres on (a cluster member on the labelling page)
rendered as empty floor."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from simulation.segments import random_segments
from simulation.simulators import MujocoSimulator, make_simulator


def _body_pixels(frame: np.ndarray) -> int:
    """Pixels of the Hopper's orange-brown body (the floor is green and white, the sky blue-grey)."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r > g + 30) & (r > b + 40)).sum())


def test_a_hopper_far_from_the_origin_is_in_view() -> None:
    sim = make_simulator("Hopper-v5", render_size=120)
    assert isinstance(sim, MujocoSimulator)
    try:
        sim.restore(random_segments("Hopper-v5", 1, 5, seed=0)[0].start)
        near = _body_pixels(sim.render())
        sim._data.qpos[0] = 8.0  # eight metres on, as after a few seconds of hopping
        mujoco.mj_forward(sim._model, sim._data)
        far = _body_pixels(sim.render())
        viewer = sim.env.unwrapped.mujoco_renderer._get_viewer("rgb_array")  # type: ignore[attr-defined]
        assert viewer.cam.lookat[0] == pytest.approx(sim._data.xpos[2][0])
        assert near > 40 and far > 0.5 * near, (near, far)
    finally:
        sim.close()
