"""Training a (small) PPO expert with checkpoints, in the layout the oracle loads.

The demos (when no expert is shipped for their environment) and the tests use it: a few minutes of
PPO. The shipped, full-strength experts of all ten environments come from ``oracle-train-experts``
(``experts/train.py``), with each environment's recipe.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from experts.loading import ExpertFiles, demo_expert_dir, normalization_path, save_vec_normalize
from simulation.registry import make_env


class Checkpoints(BaseCallback):
    """Saves the policy and its observation statistics every ``every`` steps, as
    ``<directory>/<prefix>_<steps>.zip``; stops training after ``deadline`` (``time.time()``), if given.
    """

    def __init__(
        self,
        directory: Path,
        every: int,
        prefix: str,
        deadline: float | None = None,
        report: Callable[[int, float], None] | None = None,
    ) -> None:
        """``report(steps, steps_per_second)`` is called at each checkpoint (e.g. for a log
        without a progress bar), the rate counted since this run (or resume) started."""
        super().__init__()
        self.directory, self.every, self.prefix, self.deadline = directory, every, prefix, deadline
        self.report = report
        self.stopped_by_deadline = False
        self._next = every
        self._started = (time.perf_counter(), 0)

    def _on_training_start(self) -> None:
        # Resumed runs start counting from where they are.
        self._next = (self.num_timesteps // self.every + 1) * self.every
        self._started = (time.perf_counter(), self.num_timesteps)

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            save_expert(self.model, self.directory / f"{self.prefix}_{self.num_timesteps:09d}.zip")
            if self.report is not None:
                since, steps = self._started
                self.report(self.num_timesteps, (self.num_timesteps - steps) / max(time.perf_counter() - since, 1e-9))
        if self.deadline is not None and time.time() > self.deadline:
            self.stopped_by_deadline = True
            return False
        return True


def save_expert(model: BaseAlgorithm, path: Path) -> None:
    """Save a model and, if it trained on a ``VecNormalize``, its observation statistics beside it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    venv = model.get_env()
    if venv is not None:
        save_vec_normalize(venv, normalization_path(path))


def train_expert(
    env_id: str,
    expert_dir: Path,
    *,
    timesteps: int,
    seed: int = 0,
    n_checkpoints: int = 4,
    n_envs: int = 4,
    progress_bar: bool = False,
) -> Path:
    """Train PPO (SB3 defaults, 4 envs, observation normalisation) and save it as an expert.

    Returns:
        The path of the final expert, ``<expert_dir>/<env_id>/ppo_seed<seed>.zip``; checkpoints go
        to ``<expert_dir>/<env_id>/checkpoints/``.
    """
    torch.set_num_threads(1)
    # Made as everywhere (simulation.registry): Meta-World's id and a user's own class need it.
    venv = VecNormalize(make_vec_env(lambda: make_env(env_id), n_envs=n_envs, seed=seed), norm_reward=True)
    n_steps = max(64, min(2048, timesteps // (n_envs * 2)))
    model = PPO(
        "MlpPolicy", venv, n_steps=n_steps, batch_size=min(64, n_steps * n_envs), seed=seed, device="cpu", verbose=0
    )
    env_dir = expert_dir / env_id
    callback = Checkpoints(env_dir / "checkpoints", max(1, timesteps // max(n_checkpoints, 1)), f"ppo_seed{seed}")
    model.learn(total_timesteps=timesteps, callback=callback, progress_bar=progress_bar)
    path = env_dir / f"ppo_seed{seed}.zip"
    save_expert(model, path)
    return path


def demo_experts(env_id: str, given: Path | None, *, train_steps: int) -> Path:
    """The expert directory of a demo: ``given``, else the shipped experts of ``env_id``, else
    ``demo_experts/``, where a small PPO expert is trained first if it holds none (said on stdout)."""
    expert_dir = demo_expert_dir(env_id, given)
    if not ExpertFiles.find(expert_dir, env_id).experts:
        print(f"No expert for {env_id} in {expert_dir}: training a small PPO expert "
              f"({train_steps:,} steps, a few minutes on two cores).")  # fmt: skip
        started = time.perf_counter()
        path = train_expert(env_id, expert_dir, timesteps=train_steps, seed=0, n_checkpoints=4, progress_bar=True)
        print(f"trained {path} in {time.perf_counter() - started:.0f} s")
    return expert_dir


def add_demo_expert_arguments(parser: argparse.ArgumentParser) -> None:
    """The demos' ``--expert-dir`` and ``--train-steps`` (see ``demo_experts``)."""
    parser.add_argument("--expert-dir", type=Path, default=None,
                        help="default: the shipped experts, else demo_experts/ (trained if empty)")  # fmt: skip
    parser.add_argument(
        "--train-steps", type=int, default=200_000, help="PPO steps of a demo expert, if one is trained"
    )
