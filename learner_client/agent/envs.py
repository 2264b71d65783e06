"""The learner's environments: segments recorded with exact start states, and the learned reward.

``RecordingEnv`` is a gymnasium env over the oracle's own simulator (same restore code, so every
snapshot it takes replays bit-exactly on the oracle). It cuts each episode into segments starting
at a random phase, so feedback covers every part of an episode, not only the steps after reset.

``LearnedRewardVecEnv`` replaces the reward with the joint learned reward of exactly the pair the
agent acted on, ``(obs_t, a_t)`` (the authors' code scored ``(obs_{t+1}, a_t)``), and keeps the true
reward in ``info["true_reward"]`` for logging.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from learner_client.reward.joint import JointReward
from learner_client.segments import RecordedSegment
from protocol import Segment, SimState, ValidationError
from protocol.limits import MAX_SEGMENT_STEPS
from simulation.simulators import Simulator, make_simulator

log = logging.getLogger(__name__)


class RecordingEnv(gym.Env[np.ndarray, Any]):
    """One env over ``make_simulator(env_id)`` that records segments of ``segment_length`` steps.

    Resets draw their seed from the env's own generator when none is given, so highway-env
    snapshots (seed plus action history) are always known.

    Args:
        env_id: an environment with an exact-restore simulator.
        segment_length: steps per segment (the paper: 50).
        sink: receives every completed segment.
        min_length: a segment cut short by the episode's end is kept if it has this many steps
            (Hopper's early episodes last about 20 steps: without them there would be nothing to ask).
        seed: seeds resets and segment phases.

    Raises:
        ValueError: ``segment_length`` outside 1 to the protocol's ``MAX_SEGMENT_STEPS``, or
            ``min_length`` outside 1 to ``segment_length``.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env_id: str,
        segment_length: int,
        sink: Callable[[RecordedSegment], None],
        seed: int = 0,
        min_length: int | None = None,
    ) -> None:
        if not 1 <= segment_length <= MAX_SEGMENT_STEPS:  # a longer segment would fail in the agent's step
            raise ValueError(f"segment_length must be 1-{MAX_SEGMENT_STEPS} steps, got {segment_length}")
        if min_length is not None and not 1 <= min_length <= segment_length:
            raise ValueError(f"min_length must be 1-{segment_length} (the segment length), got {min_length}")
        self.sim: Simulator = make_simulator(env_id)
        self.observation_space = self.sim.observation_space
        self.action_space = self.sim.action_space
        self.segment_length, self.sink = segment_length, sink
        self.min_length = max(1, segment_length // 5) if min_length is None else min_length
        self._rng = np.random.default_rng(seed)
        self._discrete = isinstance(self.action_space, gym.spaces.Discrete)
        self._obs: np.ndarray = np.zeros(self.observation_space.shape or ())
        self._t, self._phase = 0, 0
        self._start: SimState | None = None
        self._start_t = 0
        self._observations: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self.invalid_segments = 0
        """Segments dropped because the protocol refuses them (non-finite values)."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        episode_seed = int(self._rng.integers(2**31)) if seed is None else seed
        self._obs = self.sim.reset(seed=episode_seed)
        self._t, self._phase = 0, int(self._rng.integers(self.segment_length))
        self._start = None
        return self._policy_obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._t >= self._phase and (self._t - self._phase) % self.segment_length == 0:
            try:
                self._start, self._start_t = self.sim.snapshot(), self._t
            except ValidationError as error:  # a state the protocol refuses (NaN): no segment here
                self.invalid_segments += 1
                log.warning("no segment from a state the protocol refuses: %s", error)
            self._observations, self._actions, self._rewards = [], [], []
        stored = np.asarray(action, dtype=np.int64).reshape(()) if self._discrete else np.array(action, np.float64)
        if self._start is not None:
            self._observations.append(self._obs)
            self._actions.append(stored)
        obs, reward, terminated, truncated = self.sim.step(stored)
        self._t += 1
        if self._start is not None:
            self._rewards.append(reward)
            ended = terminated or truncated
            if len(self._actions) == self.segment_length or (ended and len(self._actions) >= self.min_length):
                self._emit(obs, terminated, truncated)
        if terminated or truncated:
            self._start = None  # a shorter remainder is dropped
        self._obs = obs
        return self._policy_obs(), reward, terminated, truncated, {}

    def _emit(self, next_obs: np.ndarray, terminated: bool, truncated: bool) -> None:
        """Send the segment just completed; ``next_obs`` is the observation after its last action."""
        assert self._start is not None
        start, self._start = self._start, None
        try:
            segment = Segment(np.stack(self._observations), np.stack(self._actions), start)
        except ValidationError as error:  # e.g. a NaN in a diverged simulation: not worth a crash
            self.invalid_segments += 1
            log.warning("dropped a segment the protocol refuses: %s", error)
            return
        recorded = RecordedSegment(segment, np.asarray(self._rewards), self._start_t, next_observation=next_obs,
                                   terminated=terminated, truncated=truncated)  # fmt: skip
        self.sink(recorded)

    def _policy_obs(self) -> np.ndarray:
        return self._obs.astype(self.observation_space.dtype, copy=False)  # type: ignore[arg-type]

    def close(self) -> None:
        self.sim.close()


class LearnedRewardVecEnv(VecEnvWrapper):
    """Replaces the reward with ``joint_reward(obs_t, a_t)``; the env's own is kept in
    ``info["true_reward"]``. Sits directly on the recording envs (raw observations), under any
    observation normalisation.

    Attributes:
        reward_seconds: time spent scoring (the learner's own overhead on the step path).
        learned_returns: undiscounted returns under the learned reward (as scored at each step) of
            the last ``RETURN_MEMORY`` episodes: beside the true return, it tells a policy that
            exploits the learned reward (learned up, true down) from one that stops learning.
        scored_steps, clipped_steps: agent steps scored by a model, and of them those scored below ``-shift``
            std, which the survival shift's clip pays 0 (every such pose the same: no signal), or would with
            ``--reward-clip`` (unclipped they pay less than 0: less than ending the episode).
    """

    RETURN_MEMORY = 100
    """Episodes in ``learned_returns`` (SB3's own ``ep_rew_mean`` is over 100 too)."""

    def __init__(self, venv: VecEnv, joint_reward: JointReward) -> None:
        super().__init__(venv)
        self.joint_reward = joint_reward
        self._obs: Any = None
        self._actions: np.ndarray | None = None
        self.reward_seconds = 0.0
        self._episode_returns = np.zeros(venv.num_envs)
        self.learned_returns: deque[float] = deque(maxlen=self.RETURN_MEMORY)
        self.scored_steps = 0
        self.clipped_steps = 0

    def reset(self) -> Any:
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, true_rewards, dones, infos = self.venv.step_wait()
        assert self._obs is not None and self._actions is not None, "step before reset"
        started = time.perf_counter()
        rewards = self.joint_reward(self._obs, self._actions)  # the pair the agent acted on
        self.reward_seconds += time.perf_counter() - started
        if self.joint_reward.snapshot is not None:
            self.scored_steps += len(rewards)
            if self.joint_reward.current_shift:  # clipped, those steps pay exactly 0
                self.clipped_steps += int(np.count_nonzero(rewards <= 0.0))
        for info, true_reward in zip(infos, true_rewards, strict=True):
            info["true_reward"] = float(true_reward)
        self._episode_returns += rewards
        for i in np.flatnonzero(dones):
            self.learned_returns.append(float(self._episode_returns[i]))
            self._episode_returns[i] = 0.0
        self._obs = obs  # after a done, the reset observation: the next action is taken there
        return obs, rewards, dones, infos
