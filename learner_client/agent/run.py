"""One learner run: the agent, its environments, the reward trainer, the dispatcher and the log.

The agent's PPO settings are the environment's expert recipe (``experts/data``), the same
for the learned and the true reward, so the two are compared at equal settings. Observations
are normalised for the policy only; the reward models see raw observations.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from enum import Enum
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from common import settings
from experts.loading import ALGORITHMS as ALGORITHMS  # re-exported: evaluation and bench load runs with it
from experts.loading import load_vec_normalize, save_vec_normalize
from experts.recipes import load_recipes
from learner_client.agent.algorithms import algorithm_class
from learner_client.agent.callback import FeedbackCallback, HParamValue, RunLog
from learner_client.agent.envs import LearnedRewardVecEnv, RecordingEnv
from learner_client.agent.resume import check_resume, record_resume, write_config
from learner_client.agent.stopping import FEEDBACK_STOP_S, StopRequest
from learner_client.config import LearnerConfig, RewardSource
from learner_client.feedback.process import FeedbackSide
from learner_client.messages import EncoderSpec, load_model_message, save_model_message
from learner_client.reward.joint import JointReward
from learner_client.segments import RecordedSegment

log = logging.getLogger(__name__)

REWARD_MODELS_FILE = "reward_models.npz"


@dataclass
class RunSummary:
    """What a run did, as printed and written to ``summary.json``."""

    env_id: str
    algorithm: str
    reward: str
    timesteps: int
    """Environment steps the agent took (``--timesteps``, to a multiple of ``n_envs``; fewer if stopped)."""
    wall_s: float
    steps_per_s: float
    final_return: float | None
    """Mean true return of the last 20 finished episodes."""
    feedback: dict[str, int] = field(default_factory=dict)
    """Training items per type (a description trains one per cluster its segment touches)."""
    unlabelled: dict[str, int] = field(default_factory=dict)
    """Answered items per type that carried no label (skipped; corrections that found nothing better)."""
    asked_per_type: dict[str, int] = field(default_factory=dict)
    """Items asked per type (segments, pairs or start states), answered or not."""
    asked_items: int = 0
    failed_queries: int = 0
    reward_correlation: dict[str, float] = field(default_factory=dict)
    reward_quality: dict[str, float] = field(default_factory=dict)
    """Each type's agreement with the feedback it did not train on, at the end (the gates' source)."""
    latency_p50_ms: float | None = None
    overhead_s: float = 0.0
    """Agent-thread time spent scoring steps with the learned reward."""
    wait_s: float = 0.0
    """Agent-thread time blocked on the feedback side (waking the planner, the model swap lock)."""
    reward_versions: int = 0
    agent_cpu_s: float = 0.0
    """CPU time of the agent's process (this attempt: a resumed run counts from its restart)."""
    feedback_cpu_s: float = 0.0
    """CPU time of the feedback process, of it its reward training and its query planning (this attempt)."""
    training_cpu_s: float = 0.0
    planning_cpu_s: float = 0.0
    unanswered_queries: int = 0
    """Queries still unanswered at the end (they stay pending in the query log; a resumed run asks them again)."""

    def describe(self) -> str:
        timing = (f"in {self.wall_s:.0f} s ({self.steps_per_s:,.0f} steps/s)" if self.steps_per_s > 0
                  else "(already trained: nothing left to time)")  # fmt: skip
        lines = [
            f"{self.env_id} {self.algorithm.upper()} on the {self.reward} reward: {self.timesteps:,} steps {timing}, "
            "final true return "
            + (f"{self.final_return:.1f}" if self.final_return is not None else "n/a (no finished episode)"),
        ]
        if self.reward == RewardSource.LEARNED:
            lines.extend(self._feedback_lines())
            corr = self.reward_correlation
            if corr:
                lines.append(
                    f"  learned vs true reward on held-out segments: r = {corr.get('step', 0):.2f} per step, "
                    f"{corr.get('segment', 0):.2f} per segment"
                    + ("  <- does NOT rank the agent's behaviour like the true reward" if corr.get("segment", 0) <= 0
                       else "")
                )  # fmt: skip
                if self._per_type():
                    lines.append(f"  per type, held-out r per step (validation quality): {self._per_type()}")
            latency = f"{self.latency_p50_ms:.1f} ms" if self.latency_p50_ms is not None else "n/a"
            lines.append(
                f"  answer latency p50 {latency}; agent waited {self.wait_s:.3f} s; "
                f"reward scoring {self.overhead_s:.1f} s; {self.reward_versions} reward models published"
            )
            lines.append(
                f"  CPU: agent {self.agent_cpu_s:.0f} s, feedback process {self.feedback_cpu_s:.0f} s "
                f"(reward training {self.training_cpu_s:.0f} s, query planning {self.planning_cpu_s:.0f} s)"
            )
        return "\n".join(lines)

    def _feedback_lines(self) -> list[str]:
        """Items asked and training items per type, and why the two differ."""
        per_type = []
        for t in dict.fromkeys([*self.asked_per_type, *self.feedback]):
            unlabelled = self.unlabelled.get(t, 0)
            per_type.append(f"{t} {self.asked_per_type.get(t, 0)} -> {self.feedback.get(t, 0)}"
                            + (f" ({unlabelled} unlabelled)" if unlabelled else ""))  # fmt: skip
        unanswered = f", {self.unanswered_queries} queries unanswered" if self.unanswered_queries else ""
        return [
            f"  feedback, items asked -> training items: {', '.join(per_type)}",
            f"    ({self.asked_items} items asked, {self.failed_queries} queries failed{unanswered}; an answered item "
            "trains one item, a description one per cluster its segment touches, and an unlabelled one none: "
            "skipped, or a correction that found nothing better)",
        ]

    def _per_type(self) -> str:
        corr, quality = self.reward_correlation, self.reward_quality
        return ", ".join(
            f"{t} {corr[t]:.2f}" + (f" ({quality[t]:.2f})" if t in quality else "") for t in self.feedback if t in corr
        )


def make_vec_env(config: LearnerConfig, sink: Callable[[RecordedSegment], None]) -> VecEnv:
    def make(i: int) -> gym.Env[Any, Any]:
        env = RecordingEnv(config.env_id, config.segment_length, sink, seed=config.seed * 1000 + i)
        return Monitor(env)

    return DummyVecEnv([lambda i=i: make(i) for i in range(config.n_envs)])  # type: ignore[misc]


def algorithm_kwargs(config: LearnerConfig) -> dict[str, Any]:
    """The algorithm's settings for ``config``'s run: its env's expert recipe where the recipe trains the same
    algorithm (PPO on HalfCheetah-v5 and Walker2d-v5), else SB3's defaults (PPO on Hopper-v5, whose recipe is SAC)."""
    recipe = load_recipes().get(config.env_id)
    if config.algorithm == "ppo" and recipe is not None and recipe.algorithm == "ppo":
        return {"gamma": recipe.gamma, "policy_kwargs": recipe.sb3_policy_kwargs(), **recipe.algorithm_kwargs}
    return {}


class _Checkpoint(BaseCallback):
    """Saves the agent, its normalisation and the reward models it scores with every ``every``
    steps (a crashed run resumes there, scoring with the same models until new ones arrive)."""

    def __init__(self, run_dir: Path, every: int, env: VecEnv) -> None:
        super().__init__()
        self.run_dir, self.every, self.env, self._last = run_dir, every, env, 0
        self.side: FeedbackSide | None = None

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.every:
            self._last = self.num_timesteps
            self.save()
        return True

    def save(self) -> None:
        self.model.save(self.run_dir / "agent.zip")
        save_vec_normalize(self.env, self.run_dir / "normalization.npz")
        if self.side is not None and self.side.last_model is not None:
            save_model_message(self.side.last_model, self.run_dir / REWARD_MODELS_FILE)


def run_learner(config: LearnerConfig, stop: StopRequest | None = None) -> RunSummary:
    """Train the agent for ``config.total_timesteps`` (resuming the run directory if it has a
    checkpoint), and return (and write) its summary.

    Args:
        stop: ends the run early but in order (checkpoint, summary; the same command resumes it).
            None: one that SIGTERM and SIGINT set is installed for the call (on the main thread).
    """
    if stop is None:
        with StopRequest().installed() as installed:
            return run_learner(config, installed)
    torch.set_num_threads(1)
    run_dir = config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    changes = check_resume(config)  # before anything is written: a refused resume leaves the run as it was
    write_config(config)
    (run_dir / "config.toml").write_text(settings.to_toml(config))  # learner-client --config reads it back
    learned = config.reward is RewardSource.LEARNED
    joint_reward = JointReward.of(config)
    side: FeedbackSide | None = None
    sink = _Sink()
    base_env = make_vec_env(config, sink)
    spec = _encoder_spec(base_env)
    reward_env = LearnedRewardVecEnv(base_env, joint_reward) if learned else None
    inner: VecEnv = reward_env if reward_env is not None else base_env
    kwargs = algorithm_kwargs(config)
    env: VecEnv = (
        VecNormalize(inner, norm_obs=True, norm_reward=True, gamma=kwargs.get("gamma", 0.99))
        if config.algorithm == "ppo"
        else inner
    )
    algorithm = algorithm_class(config.algorithm)
    checkpoint = run_dir / "agent.zip"
    if checkpoint.is_file():
        model = algorithm.load(checkpoint, env=env, device="cpu")
        load_vec_normalize(env, run_dir / "normalization.npz")
        print(f"resuming {run_dir} at {model.num_timesteps:,} steps")
    else:
        model = algorithm("MlpPolicy", env, seed=config.seed, device="cpu", verbose=0, **kwargs)
    record_resume(run_dir, int(model.num_timesteps), changes)
    _keep_earlier_progress(run_dir / "logs")
    model.set_logger(configure(str(run_dir / "logs"), ["csv", "tensorboard"]))
    saver = _Checkpoint(run_dir, config.checkpoint_every, env)
    callbacks: list[BaseCallback] = [saver, _StopWhenRequested(stop)]
    feedback: FeedbackCallback | None = None
    metrics = ["rollout/ep_rew_mean", *(["rollout/learned_ep_rew_mean", "reward/corr_segment"] if learned else [])]
    run_log = RunLog(config.log_interval, hparams(config, kwargs), metrics)
    remaining = config.total_timesteps - model.num_timesteps

    finished = threading.Event()

    def feedback_deadline() -> float:  # read again while waiting: a signal brings it forward
        return stop.deadline(FEEDBACK_STOP_S)

    try:
        # -- the feedback process (not started once a stop was asked for: nothing would use it)
        if learned and not stop.requested:
            side = FeedbackSide(config, spec, joint_reward)
            saver.side = side
            if checkpoint.is_file() and (run_dir / REWARD_MODELS_FILE).is_file():
                side.publish(load_model_message(run_dir / REWARD_MODELS_FILE))
            side.start(cancelled=lambda: stop.requested)
            sink.target = side.add_segment
            feedback = FeedbackCallback(side, joint_reward, reward_env, choices_path=run_dir / "logs" / "choices.csv")
            callbacks.append(feedback)
            run_log.extra.append(feedback.log_metrics)
            _stop_alongside(side, stop, until=finished)
        # -- training, until its end or a stop request
        started = time.perf_counter()  # after the feedback process's start-up: steps/s is the agent's
        if remaining > 0 and not stop.requested:
            model.learn(
                remaining, callback=CallbackList([*callbacks, run_log]),
                log_interval=None,  # type: ignore[arg-type]  # SB3 takes None (no rows of its own): run_log's
                reset_num_timesteps=False, progress_bar=config.progress_bar,
            )  # fmt: skip
        remaining = int(model.num_timesteps) - (config.total_timesteps - remaining)  # steps taken (fewer if stopped)
        wall_s = time.perf_counter() - started
        if stop.requested:
            print(f"stopped by {stop.describe()} at {model.num_timesteps:,} steps: checkpointing (the same command "
                  "resumes the run)", flush=True)  # fmt: skip
        # -- checkpoint and summary
        saver.model = model
        saver.save()
        if side is not None:
            side.stop(deadline=feedback_deadline)
        if feedback is not None:
            feedback.write_choices()  # those made after the last log row
        return _summarise(config, model, wall_s, remaining, feedback)
    finally:
        finished.set()
        if side is not None:
            side.stop(deadline=feedback_deadline)
        env.close()


def hparams(config: LearnerConfig, algorithm_kwargs: dict[str, Any]) -> dict[str, HParamValue]:
    """The run's settings as TensorBoard hparams: every ``LearnerConfig`` field, and the algorithm's
    settings from the recipe (``algorithm.<name>``), as numbers, booleans or text."""
    settings_of_run = {f.name: getattr(config, f.name) for f in fields(config)}
    settings_of_run.update({f"algorithm.{k}": v for k, v in algorithm_kwargs.items() if k != "policy_kwargs"})
    return {name: _hparam_value(value) for name, value in settings_of_run.items()}


def _hparam_value(value: object) -> HParamValue:
    if isinstance(value, Enum):
        return str(value.value)
    if isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if value is None:
        return "none"
    if isinstance(value, dict):
        return ",".join(f"{_hparam_value(k)}={_hparam_value(v)}" for k, v in value.items()) or "none"
    if isinstance(value, tuple | list):
        return ",".join(str(_hparam_value(v)) for v in value) or "none"
    return str(value)


def _stop_alongside(side: FeedbackSide, stop: StopRequest, until: threading.Event, poll_s: float = 0.1) -> None:
    """Tell the feedback process to stop as soon as a stop is requested, from a thread: it then
    stops while the agent ends its update and writes its checkpoint, not after."""

    def watch() -> None:
        while not until.wait(poll_s):
            if stop.requested:
                side.ask_to_stop()
                return

    threading.Thread(target=watch, name="stop-feedback", daemon=True).start()


def _keep_earlier_progress(log_dir: Path) -> None:
    """SB3's CSV logger truncates ``progress.csv``: a resumed run first renames the earlier one to
    ``progress.<k>.csv`` (``plots.read_progress`` reads them all, in order)."""
    current = log_dir / "progress.csv"
    if current.is_file() and current.stat().st_size > 0:
        k = 1
        while (log_dir / f"progress.{k}.csv").exists():
            k += 1
        current.rename(log_dir / f"progress.{k}.csv")


class _StopWhenRequested(BaseCallback):
    """Ends training at the next step once a stop is requested (SIGTERM, SIGINT); the run is then
    checkpointed and summarised as usual, so the same command resumes it (a benchmark driver
    stopping its cells relies on this)."""

    def __init__(self, stop: StopRequest) -> None:
        super().__init__()
        self.stop = stop

    def _on_step(self) -> bool:
        return not self.stop.requested


class _Sink:
    """Where the recording envs send segments: the feedback process once it runs, else nowhere
    (the true-reward baseline records nothing it would use)."""

    def __init__(self) -> None:
        self.target: Callable[[RecordedSegment], None] | None = None

    def __call__(self, recorded: RecordedSegment) -> None:
        if self.target is not None:
            self.target(recorded)


def _encoder_spec(venv: VecEnv) -> EncoderSpec:
    action_space = venv.action_space
    discrete = int(action_space.n) if isinstance(action_space, gym.spaces.Discrete) else None
    action_dim = 1 if discrete is not None else int(np.prod(action_space.shape))  # type: ignore[arg-type]
    return EncoderSpec(tuple(venv.observation_space.shape or ()), action_dim, discrete)


def _summarise(
    config: LearnerConfig, model: BaseAlgorithm, wall_s: float, steps: int, feedback: FeedbackCallback | None
) -> RunSummary:
    episodes = [info["r"] for info in list(model.ep_info_buffer or [])[-20:]]
    summary = RunSummary(
        env_id=config.env_id,
        algorithm=config.algorithm,
        reward=config.reward.value,
        timesteps=int(model.num_timesteps),
        wall_s=wall_s,
        steps_per_s=steps / wall_s if wall_s > 0 else 0.0,
        final_return=float(np.mean(episodes)) if episodes else None,
        agent_cpu_s=time.process_time(),
    )
    if feedback is not None:
        stats = feedback.side.stats
        summary.feedback = dict(stats.counts)
        summary.unlabelled = dict(stats.unlabelled)
        summary.asked_per_type = dict(stats.asked_per_type)
        summary.asked_items = stats.asked_items
        summary.unanswered_queries = stats.in_flight
        summary.failed_queries = stats.failed_queries
        summary.reward_correlation = dict(stats.correlation)
        summary.reward_quality = dict(stats.quality)
        summary.latency_p50_ms = stats.latency_p50_ms
        summary.overhead_s = feedback.reward_env.reward_seconds if feedback.reward_env is not None else 0.0
        summary.wait_s = feedback.wait_s()
        summary.reward_versions = feedback.side.models_received
        summary.feedback_cpu_s = stats.cpu_s
        summary.training_cpu_s, summary.planning_cpu_s = stats.training_cpu_s, stats.planning_cpu_s
    (config.run_dir / "summary.json").write_text(json.dumps(asdict(summary), indent=2))
    return summary
