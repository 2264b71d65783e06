"""The peer's training curve: the rows ``bench.learning.peer.TrueReturnLog`` writes (imitation itself
is not needed: the wrapper sits on any SB3 vec env with a ``Monitor`` inside)."""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from bench.learning.curves import downsampled_progress
from bench.learning.peer import TrueReturnLog, iteration_plan


def _monitored(seed: int) -> gym.Env:
    env = Monitor(gym.wrappers.TimeLimit(gym.make("CartPole-v1").unwrapped, max_episode_steps=30))
    env.reset(seed=seed)
    return env


def test_rows_every_interval_with_the_monitors_mean_return(tmp_path: Path) -> None:
    venv = DummyVecEnv([lambda: _monitored(0), lambda: _monitored(1)])
    path = tmp_path / "logs" / "progress.csv"
    log = TrueReturnLog(venv, path, every=40)
    log.reset()
    returns: list[float] = []
    for _ in range(105):
        _, _, _, infos = log.step(np.zeros(2, dtype=np.int64))
        returns.extend(info["episode"]["r"] for info in infos if "episode" in info)
    log.flush()
    log.flush()  # nothing new: no second row
    with path.open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["time/total_timesteps"]) for r in rows] == [40, 80, 120, 160, 200, 210]
    assert returns, "an episode of constant pushes ends within 30 steps"
    assert float(rows[-1]["rollout/ep_rew_mean"]) == pytest.approx(np.mean(returns[-100:]), abs=1e-4)
    curve = downsampled_progress(tmp_path / "logs")  # what the grid keeps of it
    assert curve["timesteps"][-1] == 210.0
    assert curve["rollout/ep_rew_mean"][-1] == float(rows[-1]["rollout/ep_rew_mean"])


@pytest.mark.parametrize(("rollout", "steps"), [(512, 505_344), (8192, 516_096)])
def test_the_peer_plans_whole_rollouts_near_the_learner_s_steps(rollout: int, steps: int) -> None:
    """imitation trains the agent once per iteration and once more for its initial comparisons, each round
    rounded up to whole rollouts: the plan makes every round whole rollouts, together within one rollout
    per round of the learner's 500k (HalfCheetah-v5's rollouts of 512; Hopper-v5's 2,048 x 4 steps)."""
    iterations, total = iteration_plan(500_000, rollout)
    per_round = total // iterations
    assert iterations == 20 and total % iterations == 0 and per_round % rollout == 0
    assert (iterations + 1) * per_round == steps
    assert abs(steps - 500_000) <= (iterations + 1) * rollout / 2
