"""The paper's ten environments, made the same way everywhere (training, the oracle, learners)."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym

MUJOCO_ENV_IDS = ("HalfCheetah-v5", "Walker2d-v5", "Swimmer-v5", "Ant-v5", "Hopper-v5", "Humanoid-v5")
HIGHWAY_ENV_IDS = ("merge-v0", "highway-fast-v0", "roundabout-v0")
METAWORLD_ENV_IDS = ("sweep-into-v3",)
ENV_IDS = (*MUJOCO_ENV_IDS, *HIGHWAY_ENV_IDS, *METAWORLD_ENV_IDS)
"""Every environment id the project knows (Meta-World by its task name)."""


def make_env(env_id: str, seed: int | None = None, render_size: int | None = None) -> gym.Env[Any, Any]:
    """Make one of ``ENV_IDS``.

    Args:
        seed: Meta-World's task-list seed (the other envs are seeded at reset).
        render_size: with it, ``env.render()`` returns ``rgb_array`` frames of this height (and
            width, but for highway-env, whose frames have their own fixed size). MuJoCo renders
            offscreen through ``MUJOCO_GL`` (``egl`` works without a display or GPU).

    Raises:
        ValueError: an unknown id.
    """
    mujoco_render: dict[str, Any] = {}
    if render_size is not None:
        mujoco_render = {"render_mode": "rgb_array", "width": render_size, "height": render_size}
    if env_id in MUJOCO_ENV_IDS:
        return gym.make(env_id, **mujoco_render)
    if env_id in HIGHWAY_ENV_IDS:
        import highway_env  # noqa: F401  (registers the ids)

        with warnings.catch_warnings():  # merge-v0 and roundabout-v0 warn that a v1 exists
            warnings.simplefilter("ignore")
            return gym.make(env_id, render_mode=None if render_size is None else "rgb_array")
    if env_id in METAWORLD_ENV_IDS:
        import metaworld  # noqa: F401  (registers Meta-World/MT1)

        return gym.make("Meta-World/MT1", env_name=env_id, seed=seed, **mujoco_render)
    raise ValueError(f"unknown environment {env_id!r}; known: {', '.join(ENV_IDS)}")
