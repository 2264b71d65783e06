"""A MuJoCo environment the project does not know: a ball on a rail, defined here only, to show that
a user's own environment is served without editing the project (``--env tests.support.toy_env:SlidingBall``)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.spaces import Box

XML = """<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="ball" pos="0 0 0.1">
      <joint name="rail" type="slide" axis="1 0 0" damping="0.5"/>
      <geom type="sphere" size="0.05" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="rail" gear="5" ctrllimited="true" ctrlrange="-1 1"/></actuator>
</mujoco>
"""


def _model_path() -> str:
    path = Path(tempfile.gettempdir()) / "rlhf_sliding_ball.xml"
    if not path.is_file() or path.read_text() != XML:
        path.write_text(XML)
    return str(path)


class SlidingBall(MujocoEnv):
    """Push the ball to the right along its rail, as fast as possible.

    The reward of a step is the ball's velocity along the rail, less a small cost of the push.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 50}
    max_episode_steps = 200

    def __init__(self, **kwargs: Any) -> None:
        observation_space = Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        MujocoEnv.__init__(self, _model_path(), 2, observation_space=observation_space, **kwargs)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        before = float(self.data.qpos[0])
        self.do_simulation(action, self.frame_skip)
        velocity = (float(self.data.qpos[0]) - before) / self.dt
        reward = velocity - 0.01 * float(np.square(action).sum())
        return self._get_obs(), reward, False, False, {"x_velocity": velocity}

    def reset_model(self) -> np.ndarray:
        noise = self.np_random.uniform(-0.05, 0.05, size=2)
        self.set_state(self.init_qpos + noise[:1], self.init_qvel + noise[1:])
        return self._get_obs()

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)
