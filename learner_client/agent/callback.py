"""The SB3 callback, and SAC replay-buffer relabelling.

The callback tells the feedback process where training is, takes in its new reward models, and
logs its counters. Nothing here waits on the network or scores candidates: that all happens in
the feedback process, and the agent scores its steps with whatever model arrived last.
"""

from __future__ import annotations

import statistics
import time

from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

from learner_client.agent.envs import LearnedRewardVecEnv
from learner_client.feedback.process import FeedbackSide
from learner_client.reward.joint import JointReward


def relabel_replay_buffer(
    buffer: ReplayBuffer, joint_reward: JointReward, model: BaseAlgorithm, chunk: int = 8192
) -> None:
    """Rescore ``buffer``'s stored transitions with the current joint reward, in place, chunk by
    chunk (SB3's off-policy agents store Box actions scaled to [-1, 1]: they are unscaled first,
    as the env received them). Safe beside sampling: each reward is replaced by a float."""
    size = buffer.buffer_size if buffer.full else buffer.pos
    policy = model.policy
    for start in range(0, size, chunk):
        stop = min(start + chunk, size)
        observations = buffer.observations[start:stop]  # (n, n_envs, *obs_shape)
        actions = buffer.actions[start:stop]
        n, n_envs = observations.shape[:2]
        flat_obs = observations.reshape(n * n_envs, *observations.shape[2:])
        flat_actions = actions.reshape(n * n_envs, *actions.shape[2:])
        if isinstance(model.action_space, spaces.Box):
            flat_actions = policy.unscale_action(flat_actions)
        rewards = joint_reward(flat_obs, flat_actions, update=False)
        buffer.rewards[start:stop] = rewards.reshape(n, n_envs)


class FeedbackCallback(BaseCallback):
    """Tells the feedback process where training is, takes in new reward models, and logs.

    Every ``check_every`` steps: sends the step count, publishes any model that arrived, and
    (off-policy agents) relabels the replay buffer when the model changed, at most every
    ``relabel_every`` steps. All of it is a few queue operations except the relabelling.

    Args:
        side: the feedback process.
        joint_reward: what the agent scores with (models are published into it).
        reward_env: the wrapper scoring the agent's steps (its scoring time is logged).
        check_every: env steps between looks.
        relabel_every: env steps between replay-buffer relabellings, at least.
    """

    def __init__(
        self,
        side: FeedbackSide,
        joint_reward: JointReward,
        reward_env: LearnedRewardVecEnv | None,
        check_every: int = 200,
        relabel_every: int = 10_000,
    ) -> None:
        super().__init__()
        self.side, self.joint_reward, self.reward_env = side, joint_reward, reward_env
        self.check_every, self.relabel_every = check_every, relabel_every
        self.relabels = 0
        self.relabel_s = 0.0
        self._last_check = -check_every
        self._last_relabel = 0
        self._relabelled_version = 0
        self._contact_s = 0.0

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last_check >= self.check_every:
            self._last_check = self.num_timesteps
            started = time.perf_counter()
            self.side.request(self.num_timesteps)
            self.side.poll()
            self._contact_s += time.perf_counter() - started
            self._maybe_relabel()
        return True

    def _maybe_relabel(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        version = self.joint_reward.version
        if not isinstance(buffer, ReplayBuffer) or version == self._relabelled_version:
            return
        if self.num_timesteps - self._last_relabel < self.relabel_every and self._relabelled_version:
            return
        started = time.perf_counter()
        relabel_replay_buffer(buffer, self.joint_reward, self.model)
        self.relabel_s += time.perf_counter() - started
        self._relabelled_version, self._last_relabel = version, self.num_timesteps
        self.relabels += 1

    def _on_rollout_end(self) -> None:
        self.log_metrics()

    def log_metrics(self) -> None:
        stats = self.side.stats
        for name, count in stats.counts.items():
            self.logger.record(f"feedback/{name}", count)
        self.logger.record("feedback/asked_items", stats.asked_items)
        self.logger.record("feedback/in_flight", stats.in_flight)
        self.logger.record("feedback/failed_queries", stats.failed_queries)
        self.logger.record("feedback/retries", stats.retries)
        if stats.latency_p50_ms is not None:
            self.logger.record("oracle/latency_p50_ms", stats.latency_p50_ms)
            self.logger.record("oracle/latency_p99_ms", stats.latency_p99_ms)
        self.logger.record("reward/version", self.joint_reward.version)
        for name, value in stats.correlation.items():
            self.logger.record(f"reward/corr_{name}", value)
        for name, value in stats.quality.items():
            self.logger.record(f"reward/quality_{name}", value)
        if self.reward_env is not None and self.reward_env.learned_returns:
            self.logger.record("rollout/learned_ep_rew_mean", statistics.fmean(self.reward_env.learned_returns))
        scoring = self.reward_env.reward_seconds if self.reward_env is not None else 0.0
        self.logger.record("learner/reward_scoring_s", scoring)
        self.logger.record("learner/relabel_s", self.relabel_s)
        self.logger.record("learner/relabels", self.relabels)
        self.logger.record("learner/planning_s", stats.planning_s)
        self.logger.record("learner/invalid_segments", sum(self.training_env.get_attr("invalid_segments")))
        self.logger.record("learner/wait_s", self.wait_s())

    def wait_s(self) -> float:
        """Time the agent's thread spent blocked on the feedback side, measured: handing the step
        count over, taking new models in, and waiting for the reward-model lock."""
        return self._contact_s + self.joint_reward.lock_wait_s
