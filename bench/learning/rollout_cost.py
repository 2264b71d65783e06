"""What a finished run's agent costs per 1,000 steps outside its updates: its policy, its environments (simulator and
segment recording) and the learned reward's scoring, played by its own final policy, so that its episodes last as
long as they did at the end of training.

A learned cell's agent process can take more CPU per step than another's (the H9k Hopper-v5 cells: 1.23 s per 1,000
steps against 0.90): this tells whether the rollouts do (an agent that stays up records more full segments and
resets less) or the rest (PPO's updates, the machine's load). Stochastic actions, as in training; one thread.

Run:  python -m bench.learning.rollout_cost runs/grid/Hopper-v5/mix/seed0 runs/grid/Hopper-v5/mix+learnshift/seed1
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class RolloutCost:
    """CPU seconds over ``steps`` agent steps (all environments together), by part."""

    steps: int
    policy_s: float
    """The policy's actions, its observation normalisation included."""
    env_s: float
    """Stepping the environments: simulator, recording, and (learned runs) the reward's scoring."""
    reward_s: float
    """Of ``env_s``, the learned reward's scoring (0 for a true-reward run)."""
    episodes: int
    segments: int

    def per_kstep(self, seconds: float) -> float:
        return 1000.0 * seconds / self.steps


def rollout_cost(run_dir: Path, steps: int, seed: int = 7) -> RolloutCost:
    """Play ``run_dir``'s final policy for ``steps`` steps through the training environments.

    Raises:
        FileNotFoundError: ``run_dir`` holds no ``agent.zip`` or ``config.json``.
    """
    import torch
    from stable_baselines3.common.vec_env import VecEnv

    from bench.learning.posture import learned_reward
    from learner_client.agent.envs import LearnedRewardVecEnv
    from learner_client.agent.evaluation import SavedPolicy
    from learner_client.agent.run import make_vec_env
    from learner_client.config import LearnerConfig
    from learner_client.segments import RecordedSegment

    torch.set_num_threads(1)
    with SavedPolicy(run_dir) as policy:  # its checks, model and observation normalisation (not its simulator)
        model, normalise = policy.model, policy.normalise
    saved = json.loads((run_dir / "config.json").read_text())
    config = LearnerConfig(env_id=saved["env_id"], n_envs=saved["n_envs"],
                           segment_length=saved["segment_length"], seed=seed)  # fmt: skip
    segments: list[RecordedSegment] = []
    env: VecEnv = make_vec_env(config, segments.append)
    reward_env: LearnedRewardVecEnv | None = None
    if (run_dir / "reward_models.npz").is_file():
        learned = learned_reward(run_dir)
        learned.publish(tuple(env.observation_space.shape or ()), int(np.prod(env.action_space.shape or (1,))))
        env = reward_env = LearnedRewardVecEnv(env, learned.joint)
    observations = env.reset()
    policy_s = env_s = 0.0
    episodes = 0
    rounds = -(-steps // config.n_envs)  # whole steps of every environment
    for _ in range(rounds):
        started = time.process_time()
        actions, _ = model.predict(normalise(observations), deterministic=False)
        acted = time.process_time()
        observations, _, dones, _ = env.step(actions)
        policy_s, env_s = policy_s + acted - started, env_s + time.process_time() - acted
        episodes += int(np.count_nonzero(dones))
    env.close()
    reward_s = 0.0 if reward_env is None else reward_env.reward_seconds
    return RolloutCost(rounds * config.n_envs, policy_s, env_s, reward_s, episodes, len(segments))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.rollout_cost", description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+")
    p.add_argument("--steps", type=int, default=20_000)
    args = p.parse_args(argv)
    print("| run | policy s | env s | of which reward | total s (per 1,000 steps) | mean episode | segments |")
    print("|---|---|---|---|---|---|---|")
    for run_dir in args.runs:
        try:
            cost = rollout_cost(run_dir, args.steps)
        except FileNotFoundError as error:
            print(f"rollout_cost: {error}", file=sys.stderr)
            return 2
        per = cost.per_kstep
        print(f"| {run_dir} | {per(cost.policy_s):.3f} | {per(cost.env_s):.3f} | {per(cost.reward_s):.3f} | "
              f"{per(cost.policy_s + cost.env_s):.3f} | {cost.steps / max(cost.episodes, 1):.0f} steps | "
              f"{cost.segments} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
