"""A person driving a discrete-action environment from a given state, one key press a step.

Used for demonstrations and corrections in highway-env: the page sends an action, the session
steps its own simulator and answers with the new frame. The steps taken become the reply's
``Segment`` (observations as the simulator gave them, so it replays exactly).
"""

from __future__ import annotations

import threading

import numpy as np

from labelling_server.render import jpeg
from protocol import Segment, SimState
from simulation.simulators import Simulator, make_simulator

HIGHWAY_KEYS = {"LANE_LEFT": "ArrowLeft", "LANE_RIGHT": "ArrowRight", "FASTER": "ArrowUp", "SLOWER": "ArrowDown"}
"""Keyboard key of each highway-env meta-action (IDLE is the space bar)."""


def action_names(sim: Simulator) -> list[str]:
    """Names of the discrete actions (highway-env's meta-actions), by index."""
    action_type = getattr(sim.env.unwrapped, "action_type", None)
    names = getattr(action_type, "actions", None)
    n = int(getattr(sim.action_space, "n", 0))
    if isinstance(names, dict):
        return [str(names.get(i, i)) for i in range(n)]
    return [str(i) for i in range(n)]


def action_keys(names: list[str]) -> list[dict[str, object]]:
    """For the page: index, name and key of each action."""
    return [
        {"index": i, "name": name, "key": HIGHWAY_KEYS.get(name, " " if name == "IDLE" else str(i + 1))}
        for i, name in enumerate(names)
    ]


class PlaySession:
    """One person's drive from ``start`` for at most ``horizon`` steps (thread-safe).

    Args:
        env_id: a discrete-action environment.
        start: where the drive begins.
        horizon: most steps; the drive also ends with the episode.
        render_size: frame size.
    """

    def __init__(self, env_id: str, start: SimState, horizon: int, render_size: int) -> None:
        self.start, self.horizon = start, horizon
        self._sim = make_simulator(env_id, render_size=render_size)
        self._lock = threading.Lock()
        self._observations: list[np.ndarray] = []
        self._actions: list[int] = []
        self._obs = self._sim.restore(start)
        self.ended = False

    def restart(self) -> bytes:
        with self._lock:
            self._obs = self._sim.restore(self.start)
            self._observations, self._actions, self.ended = [], [], False
            return jpeg(self._sim.render())

    def step(self, action: int) -> bytes:
        """Take ``action`` (ignored once the drive is over) and return the new frame.

        Raises:
            ValueError: an action outside the action space.
        """
        with self._lock:
            if not self._sim.action_space.contains(action):
                raise ValueError(f"action {action} is outside {self._sim.action_space}")
            if not self.ended:
                self._observations.append(self._obs)
                self._actions.append(action)
                self._obs, _, terminated, truncated = self._sim.step(np.asarray(action, dtype=np.int64))
                self.ended = terminated or truncated or len(self._actions) >= self.horizon
            return jpeg(self._sim.render())

    @property
    def steps(self) -> int:
        return len(self._actions)

    def segment(self) -> Segment:
        """The drive so far as a segment.

        Raises:
            ValueError: no step was taken yet.
        """
        with self._lock:
            if not self._actions:
                raise ValueError("drive at least one step before submitting")
            return Segment(
                observations=np.stack(self._observations),
                actions=np.asarray(self._actions, dtype=np.int64),
                start=self.start,
            )

    def close(self) -> None:
        self._sim.close()
