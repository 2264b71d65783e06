"""The SB3 callbacks (the run's log, the feedback process's), and SAC replay-buffer relabelling.

``RunLog`` writes a row of the run's log (``logs/progress.csv`` and TensorBoard) every
``--log-interval`` environment steps, and the run's settings as TensorBoard hparams.
``FeedbackCallback`` tells the feedback process where training is, takes in its new reward models,
and adds its counters, reward-model losses and type choices to each row (every choice also goes to
``logs/choices.csv``). Nothing here waits on the network or scores candidates: that all happens in
the feedback process, and the agent scores its steps with whatever model arrived last.
"""

from __future__ import annotations

import csv
import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import HParam

from learner_client.agent.envs import LearnedRewardVecEnv
from learner_client.feedback.process import FeedbackSide
from learner_client.messages import TypeChoiceMade
from learner_client.reward.joint import JointReward

HParamValue = bool | str | float | int
"""What TensorBoard's hparams take."""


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


class RunLog(BaseCallback):
    """A row of the run's log every ``every`` environment steps and at the end of training.

    SB3 writes a row per PPO update (per ``log_interval`` SAC episodes): three rows for 20k steps of
    4 x 2048-step rollouts. Here the rows are counted in steps, the plots' x-axis, for both
    algorithms (train ``learn`` with ``log_interval=None``): each has SB3's ``rollout/ep_rew_mean``
    and ``ep_len_mean`` (true returns: ``Monitor`` wraps the environments under any learned reward),
    ``time/fps``, what the algorithm recorded since the last row (``train/*``, its latest update's),
    and what each of ``extra`` records. At the start, the settings go to TensorBoard as hparams.

    Args:
        every: environment steps between rows.
        hparams: the run's settings, by name.
        metrics: tags of the scalars TensorBoard's hparams view shows beside the settings.
        extra: called before each row is written (to record their own values).

    Raises:
        ValueError: ``every`` below 1.
    """

    def __init__(
        self,
        every: int,
        hparams: Mapping[str, HParamValue] | None = None,
        metrics: Sequence[str] = ("rollout/ep_rew_mean",),
        extra: Sequence[Callable[[], None]] = (),
    ) -> None:
        super().__init__()
        if every < 1:
            raise ValueError(f"log rows every {every} steps: give at least 1")
        self.every, self.hparams, self.metrics, self.extra = every, dict(hparams or {}), tuple(metrics), list(extra)
        self.rows = 0
        self._last = 0
        self._started = (0.0, 0)

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps
        self._started = (time.perf_counter(), self.num_timesteps)
        if self.hparams:  # written with the first row; never to the CSV (SB3 cannot)
            hparam = HParam(self.hparams, dict.fromkeys(self.metrics, 0.0))
            self.logger.record("hparams", hparam, exclude=("stdout", "log", "json", "csv"))

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.every:
            self.write_row()
        return True

    def _on_training_end(self) -> None:
        if self.num_timesteps > self._last or self.rows == 0:
            self.write_row()

    def write_row(self) -> None:
        self._last = self.num_timesteps
        episodes = list(self.model.ep_info_buffer or [])
        if episodes:
            self.logger.record("rollout/ep_rew_mean", statistics.fmean(e["r"] for e in episodes))
            self.logger.record("rollout/ep_len_mean", statistics.fmean(e["l"] for e in episodes))
        since, at = self._started
        elapsed = max(time.perf_counter() - since, 1e-9)
        self.logger.record("time/fps", int((self.num_timesteps - at) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        for record in self.extra:
            record()
        self.logger.dump(self.num_timesteps)
        self.rows += 1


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
        choices_path: the CSV every type choice is appended to (None: none).
    """

    def __init__(
        self,
        side: FeedbackSide,
        joint_reward: JointReward,
        reward_env: LearnedRewardVecEnv | None,
        check_every: int = 200,
        relabel_every: int = 10_000,
        choices_path: Path | None = None,
    ) -> None:
        super().__init__()
        self.side, self.joint_reward, self.reward_env = side, joint_reward, reward_env
        self.check_every, self.relabel_every = check_every, relabel_every
        self.choices = ChoiceLog(choices_path, [t.value for t in side.config.feedback_types]) if choices_path else None
        self._choices_written = 0
        self.relabels = 0
        self.relabel_s = 0.0
        self._last_check = -check_every
        self._last_relabel = 0
        self._relabelled_version = 0
        self._contact_s = 0.0
        self._scored_at_row = self._clipped_at_row = 0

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

    def log_metrics(self) -> None:
        """Record the feedback side's latest counters, losses and type choice (``RunLog`` writes them)."""
        stats = self.side.stats
        for name, count in stats.counts.items():
            self.logger.record(f"feedback/{name}", count)  # training items (a description: one per cluster)
        for name, count in stats.asked_per_type.items():
            self.logger.record(f"feedback/asked_{name}", count)  # items asked
        self.logger.record("feedback/asked_items", stats.asked_items)
        self.logger.record("feedback/in_flight", stats.in_flight)
        self.logger.record("feedback/failed_queries", stats.failed_queries)
        self.logger.record("feedback/retries", stats.retries)
        if stats.latency_p50_ms is not None:
            self.logger.record("oracle/latency_p50_ms", stats.latency_p50_ms)
            self.logger.record("oracle/latency_p99_ms", stats.latency_p99_ms)
        self.logger.record("reward/version", self.joint_reward.version)
        self.logger.record("reward/shift", self.joint_reward.current_shift)
        for name, value in stats.correlation.items():
            self.logger.record(f"reward/corr_{name}", value)
        for name, value in stats.quality.items():
            self.logger.record(f"reward/quality_{name}", value)
        for name, value in stats.level_sources.items():
            self.logger.record(f"reward/level_{name}", value)
        for name, value in stats.train_loss.items():
            self.logger.record(f"reward/train_loss_{name}", value)
        for name, value in stats.validation_loss.items():
            self.logger.record(f"reward/validation_loss_{name}", value)
        for name, value in stats.epochs.items():
            self.logger.record(f"reward/epochs_{name}", value)
        if stats.rounds:
            self.logger.record("reward/rounds", stats.rounds)
            self.logger.record("reward/round_s", stats.round_seconds)
        self._log_choices()
        if self.reward_env is not None and self.reward_env.learned_returns:
            self.logger.record("rollout/learned_ep_rew_mean", statistics.fmean(self.reward_env.learned_returns))
        self._log_clipped_share()
        scoring = self.reward_env.reward_seconds if self.reward_env is not None else 0.0
        self.logger.record("learner/reward_scoring_s", scoring)
        self.logger.record("learner/relabel_s", self.relabel_s)
        self.logger.record("learner/relabels", self.relabels)
        self.logger.record("learner/planning_s", stats.planning_s)
        # Where the CPU goes: the agent's process, and the feedback process beside it (reward
        # training, query planning), which shares the agent's CPU when cores are scarce.
        self.logger.record("learner/agent_cpu_s", time.process_time())
        self.logger.record("learner/feedback_cpu_s", stats.cpu_s)
        self.logger.record("learner/training_cpu_s", stats.training_cpu_s)
        self.logger.record("learner/planning_cpu_s", stats.planning_cpu_s)
        self.logger.record("learner/invalid_segments", sum(self.training_env.get_attr("invalid_segments")))
        self.logger.record("learner/wait_s", self.wait_s())

    def _log_clipped_share(self) -> None:
        """``rollout/clipped_share``: of the agent's steps scored since the last row, the share scored below
        ``-shift`` std, where the survival shift's clip pays (with ``--reward-clip``) or would pay 0 (a clipped
        policy stuck where the reward is flat shows here first; unclipped, where a clip would bind)."""
        if self.reward_env is None:
            return
        scored, clipped = self.reward_env.scored_steps, self.reward_env.clipped_steps
        if scored > self._scored_at_row:
            share = (clipped - self._clipped_at_row) / (scored - self._scored_at_row)
            self.logger.record("rollout/clipped_share", share)
        self._scored_at_row, self._clipped_at_row = scored, clipped

    def _log_choices(self) -> None:
        """The queries chosen per type so far, and what the latest choice weighed; every choice not
        yet written goes to the choices CSV."""
        for name, count in self.side.stats.chosen.items():
            self.logger.record(f"chooser/chosen_{name}", count)
        choices = self.side.choices
        if choices:
            latest = choices[-1]
            for prefix, values in (("uncertainty", latest.uncertainties), ("weight", latest.weights),
                                   ("score", latest.scores)):  # fmt: skip
                for name, value in values.items():
                    if math.isfinite(value):  # inf: no model yet (such a type is asked first)
                        self.logger.record(f"chooser/{prefix}_{name}", value)
        self.write_choices()

    def write_choices(self) -> None:
        """Append the type choices not yet in the choices CSV (the run calls it again once the feedback
        process has stopped: choices made after the last row)."""
        choices = self.side.choices
        if self.choices is not None and len(choices) > self._choices_written:
            self.choices.append(choices[self._choices_written :])
            self._choices_written = len(choices)

    def wait_s(self) -> float:
        """Time the agent's thread spent blocked on the feedback side, measured: handing the step
        count over, taking new models in, and waiting for the reward-model lock."""
        return self._contact_s + self.joint_reward.lock_wait_s


class ChoiceLog:
    """Every type choice as a row of a CSV: the step, the type chosen, its items and why, and each
    type's uncertainty, weight, score and progress factor (empty where the strategy has none).
    Appended to, so a resumed run continues the same file, under its header (a file begun before the
    progress columns keeps its columns).

    Args:
        path: the CSV (its header is written when it is new).
        types: the run's feedback types, in the order of their columns.
    """

    def __init__(self, path: Path, types: Sequence[str]) -> None:
        self.path, self.types = path, list(types)
        self.columns = ["step", "chosen", "items", "reason"] + [
            f"{prefix}_{t}" for t in self.types for prefix in ("uncertainty", "weight", "score", "progress")
        ]
        self._header: list[str] | None = None
        """The file's header once read or written (it does not change while this process appends)."""

    def append(self, choices: Sequence[TypeChoiceMade]) -> None:
        new = not self.path.is_file() or self.path.stat().st_size == 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if new:
            self._header = self.columns
        elif self._header is None:
            with self.path.open(newline="") as file:
                self._header = next(csv.reader(file), self.columns)
        with self.path.open("a", newline="") as file:
            writer = csv.DictWriter(file, self._header, extrasaction="ignore")
            if new:
                writer.writeheader()
            for c in choices:
                row: dict[str, object] = {"step": c.step, "chosen": c.chosen, "items": c.items, "reason": c.reason}
                for prefix, values in [("uncertainty", c.uncertainties), ("weight", c.weights), ("score", c.scores),
                                       ("progress", c.progress)]:  # fmt: skip
                    row.update({f"{prefix}_{t}": v for t, v in values.items()})
                writer.writerow(row)
