"""The peer: imitation's ``PreferenceComparisons`` on the same environment, PPO and budget.

imitation 1.0.1 pins gymnasium 0.29 (v4 MuJoCo environments only) and SB3 2.2.1. Its code runs
unchanged on this project's gymnasium 1.4 and SB3 2.9, so it is installed beside them without its
pins and the peer trains on the same v5 environments as every other cell:

    pip install --no-deps --target runs/imitation imitation==1.0.1
    PYTHONPATH=runs/imitation python -m bench.learning.peer --env HalfCheetah-v5 --run-dir runs/peer

(The grid's ``peer`` config does this itself.) Settings, as the issue asks: the learner's PPO on the
environment (``algorithm_kwargs``: the expert recipe's where it trains PPO, SB3's defaults on Hopper-v5,
whose recipe is SAC; the learner's four envs and its observation and reward normalisation), the same
steps (to whole rollouts, ``iteration_plan``; the HalfCheetah-v5 and Walker2d-v5 peers of ``cells.jsonl`` ran
before it, 526,848), the same number of comparisons as the learner's budget, fragments of 50 steps, imitation's
synthetic gatherer on the true reward (its defaults: Bradley-Terry choices on undiscounted returns
at temperature 1, so near-ties are coin flips and no pair is "equal"), episodes of any length
(``allow_variable_horizon``: Walker2d-v5 ends on a fall), its defaults elsewhere
(reward net ``BasicRewardNet`` on (s, a) with input normalisation, 10 % of the comparisons at the
start, a hyperbolic schedule, ``exploration_frac`` 0). It writes ``agent.zip``,
``normalization.npz``, ``config.json``, ``summary.json`` and ``logs/progress.csv`` (its training
curve on the true reward) as ``learner-client`` does, so ``learner-client evaluate`` and the report
treat it like any cell. It cannot resume: imitation saves no state to continue from, so an
interrupted peer cell starts over.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

LOG_EVERY = 2048
"""Env steps between rows of the peer's ``progress.csv`` (the learner's default ``--log-interval``)."""
ITERATION_STEPS = 25_000
"""About how many agent steps each of imitation's iterations trains (20 at the grid's 500k)."""


class TrueReturnLog(VecEnvWrapper):
    """Writes the training curve the learner's ``RunLog`` writes: every ``every`` env steps, a row
    of ``logs/progress.csv`` with ``time/total_timesteps`` and ``rollout/ep_rew_mean`` (the mean true
    return of the last 100 episodes, from the ``Monitor`` inside, as SB3 reports it). imitation's
    ``AgentTrainer`` takes no callbacks, so the curve is taken where the agent steps."""

    COLUMNS = ("time/total_timesteps", "rollout/ep_rew_mean")

    def __init__(
        self, venv: VecEnv, path: Path, every: int = LOG_EVERY, clock: Callable[[], int] | None = None
    ) -> None:
        """``clock``: the agent's own step count (imitation also steps the env to sample fragments,
        which the agent does not train on); None counts the steps taken here."""
        super().__init__(venv)
        self.path, self.every, self.clock = path, every, clock
        self._taken, self._last_row = 0, 0
        self.returns: deque[float] = deque(maxlen=100)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as f:
            csv.writer(f).writerow(self.COLUMNS)

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        self._taken += self.num_envs
        self.returns.extend(float(info["episode"]["r"]) for info in infos if "episode" in info)
        if self.steps - self._last_row >= self.every:
            self.write_row()
        return obs, rewards, dones, infos

    @property
    def steps(self) -> int:
        return self._taken if self.clock is None else self.clock()

    def flush(self) -> None:
        """The last row, at the end of training (unless one was just written)."""
        if self.steps > self._last_row:
            self.write_row()

    def write_row(self) -> None:
        self._last_row = steps = self.steps
        mean = f"{np.mean(self.returns):.4f}" if self.returns else ""
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerow((steps, mean))


def iteration_plan(timesteps: int, rollout: int) -> tuple[int, int]:
    """imitation's ``num_iterations`` and ``total_timesteps`` for an agent of about ``timesteps`` steps.

    imitation trains the agent ``num_iterations + 1`` times (its initial comparisons get a round of their
    own), each for ``total_timesteps // num_iterations`` steps, and SB3 rounds each up to whole rollouts of
    ``rollout`` steps. Asked for 500k in 20 iterations, the agent took 526,848 steps on HalfCheetah-v5
    (rollouts of 512) and 688,128 on Hopper-v5 (SB3's 2,048 x 4). Here every round is whole rollouts and the
    rounds together come as near ``timesteps`` as whole rollouts allow: 21 x 24,576 = 516,096 on Hopper-v5.
    """
    iterations = max(1, timesteps // ITERATION_STEPS)
    rollouts = max(1, round(timesteps / (iterations + 1) / rollout))
    return iterations, iterations * rollouts * rollout


def train_peer(env_id: str, seed: int, timesteps: int, comparisons: int, run_dir: Path) -> dict[str, object]:
    import torch
    from imitation.algorithms import preference_comparisons as pc
    from imitation.rewards.reward_nets import BasicRewardNet
    from imitation.util.networks import RunningNorm
    from imitation.util.util import make_vec_env
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from learner_client.agent.run import algorithm_kwargs
    from learner_client.config import LearnerConfig

    torch.set_num_threads(1)
    # the learner's PPO on env_id: its envs, and the expert recipe's settings or SB3's defaults as it takes them
    learner = LearnerConfig(env_id=env_id, algorithm="ppo")
    kwargs = algorithm_kwargs(learner)
    gamma = kwargs.get("gamma", 0.99)
    rng = np.random.default_rng(seed)
    venv = make_vec_env(env_id, rng=rng, n_envs=learner.n_envs)
    reward_net = BasicRewardNet(venv.observation_space, venv.action_space, normalize_input_layer=RunningNorm)
    agent = PPO("MlpPolicy", venv, seed=seed, device="cpu", **kwargs)
    trainer = pc.AgentTrainer(agent, reward_net, venv, rng=rng, exploration_frac=0.0)
    # as the learner: the policy sees normalised observations and rewards, the reward net raw ones
    normalised = VecNormalize(trainer.venv, norm_obs=True, norm_reward=True, gamma=gamma)
    progress = TrueReturnLog(normalised, run_dir / "logs" / "progress.csv", clock=lambda: int(agent.num_timesteps))
    agent.set_env(progress)
    iterations, total_timesteps = iteration_plan(timesteps, agent.n_steps * venv.num_envs)
    algorithm = pc.PreferenceComparisons(
        trainer,
        reward_net,
        num_iterations=iterations,
        fragmenter=pc.RandomFragmenter(rng=rng),
        preference_gatherer=pc.SyntheticGatherer(rng=rng),
        reward_trainer=pc.BasicRewardTrainer(pc.PreferenceModel(reward_net), pc.CrossEntropyRewardLoss(), rng=rng),
        fragment_length=50,
        initial_comparison_frac=0.1,
        # Walker2d and Hopper end on a fall, so episodes vary in length; imitation refuses them unless
        # told (termination leaks reward: the same survival signal the learner's reward shift gives).
        allow_variable_horizon=True,
    )
    started = time.perf_counter()
    algorithm.train(total_timesteps=total_timesteps, total_comparisons=comparisons)
    wall_s = time.perf_counter() - started
    progress.flush()
    agent.save(run_dir / "agent.zip")
    obs_rms = normalised.obs_rms
    np.savez(run_dir / "normalization.npz", mean=obs_rms.mean, var=obs_rms.var, count=obs_rms.count)
    episodes = [info["r"] for info in list(agent.ep_info_buffer or [])[-20:]]
    summary: dict[str, object] = {
        "env_id": env_id, "algorithm": "ppo", "reward": "imitation PreferenceComparisons",
        "timesteps": int(agent.num_timesteps), "wall_s": wall_s, "steps_per_s": agent.num_timesteps / wall_s,
        "final_return": float(np.mean(episodes)) if episodes else None,
        "feedback": {"comparison": len(algorithm.dataset)}, "asked_items": len(algorithm.dataset),
        "reward_correlation": {},
    }  # fmt: skip
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.peer", description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=500_000)
    p.add_argument("--budget", type=int, default=1500, help="comparisons over the run")
    p.add_argument("--run-dir", type=Path, required=True)
    args, _ = p.parse_known_args(argv)  # the grid's learner-only options (checkpoints) do not apply
    try:
        import imitation  # noqa: F401
    except ImportError:
        print("peer: imitation is not importable; see this module's docstring for the install", file=sys.stderr)
        return 2
    (args.run_dir).mkdir(parents=True, exist_ok=True)
    (args.run_dir / "config.json").write_text(json.dumps({"env_id": args.env, "algorithm": "ppo", "peer": True}))
    summary = train_peer(args.env, args.seed, args.timesteps, args.budget, args.run_dir)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
