"""Training experts, one way: ``train_seed`` trains one seed of a recipe, resumably, with
checkpoints of rising quality. ``oracle-train-experts`` (``experts/train.py``) runs it with each
environment's recipe for the shipped, full-strength experts, then evaluates and picks an ensemble;
``train_expert`` runs it with a quick recipe (SB3's PPO defaults) for the demos, when no expert is
shipped for their environment, and for the tests.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from experts.loading import (
    ALGORITHMS,
    ExpertFiles,
    demo_expert_dir,
    load_vec_normalize,
    normalization_path,
    save_vec_normalize,
)
from experts.recipes import ExpertRecipe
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


def _venv(recipe: ExpertRecipe, seed: int) -> VecEnv:
    venv: VecEnv = DummyVecEnv([_env_factory(recipe.env_id, seed + i) for i in range(recipe.n_envs)])
    venv.seed(seed)
    if recipe.normalize_observations or recipe.normalize_reward:
        venv = VecNormalize(
            venv, norm_obs=recipe.normalize_observations, norm_reward=recipe.normalize_reward, gamma=recipe.gamma
        )
    return venv


def _env_factory(env_id: str, seed: int) -> Callable[[], gym.Env[Any, Any]]:
    return lambda: make_env(env_id, seed=seed)


def _restore_normalization(venv: VecEnv, checkpoint: Path) -> None:
    load_vec_normalize(venv, normalization_path(checkpoint))


REPLAY_BUFFER = "replay_buffer.pkl"
"""Where an off-policy seed stopped by the time limit keeps its replay buffer for the next run."""


class RunMismatch(Exception):
    """A seed's run directory holds checkpoints of another algorithm than the recipe's."""


class RunBusy(Exception):
    """Another process is training this seed (two would overwrite each other's checkpoints and buffer)."""


@contextmanager
def _run_lock(run_dir: Path) -> Iterator[None]:
    """Hold ``run_dir/.lock`` while training: a second process on the same seed is refused, not raced.
    The OS drops the lock when its process dies, so a killed run never leaves a stale one."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / ".lock").open("w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            busy = f"{run_dir} is being trained by another process; wait for it or train another --seed"
            raise RunBusy(busy) from None
        yield


def train_seed(
    recipe: ExpertRecipe, seed: int, run_dir: Path, time_limit_s: float, progress_bar: bool, n_checkpoints: int = 10
) -> Path:
    """Train one seed to ``recipe.timesteps`` or the time limit, with ``n_checkpoints`` checkpoints of
    rising quality on the way (``run_dir/checkpoints/step_*.zip``); return its final model. Resumes
    from its latest checkpoint; a finished seed is not trained again."""
    with _run_lock(run_dir):
        return _train_seed(recipe, seed, run_dir, time_limit_s, progress_bar, n_checkpoints)


def _train_seed(
    recipe: ExpertRecipe, seed: int, run_dir: Path, time_limit_s: float, progress_bar: bool, n_checkpoints: int
) -> Path:
    final = run_dir / "final.zip"
    previous = _training_record(run_dir)
    if final.is_file() and not previous.get("stopped_by_time_limit", False):
        print(f"  seed {seed}: done already ({final})")
        return final
    torch.set_num_threads(1)  # 2-5x faster than 2 threads on this machine at these sizes
    venv = _venv(recipe, seed)
    checkpoints = sorted((run_dir / "checkpoints").glob("step_*.zip"))
    algorithm = ALGORITHMS[recipe.algorithm]
    buffer_path = run_dir / REPLAY_BUFFER
    if checkpoints:

        def mismatch(why: object) -> RunMismatch:
            venv.close()
            return RunMismatch(
                f"{run_dir}: cannot continue {checkpoints[-1].name} with the recipe's {recipe.algorithm.upper()} "
                f"({why}); it was trained with another recipe. Move {run_dir.parent.parent} aside to start afresh."
            )

        trained_with = previous.get("algorithm", recipe.algorithm)  # runs before it was recorded: try
        if trained_with != recipe.algorithm:
            raise mismatch(f"its training.json says {trained_with.upper()}")
        try:
            model = algorithm.load(checkpoints[-1], env=venv, device="cpu")
        except Exception as error:  # SB3 says e.g. "'ActorCriticPolicy' object has no attribute 'actor'"
            raise mismatch(error) from None
        _restore_normalization(venv, checkpoints[-1])
        print(f"  seed {seed}: resuming from {checkpoints[-1].name} ({model.num_timesteps:,} steps)")
        if isinstance(model, OffPolicyAlgorithm) and buffer_path.is_file():
            model.load_replay_buffer(buffer_path)  # SAC goes on learning from what it saw, not from scratch
    else:
        model = algorithm(  # type: ignore[call-arg]
            "MlpPolicy",
            venv,
            gamma=recipe.gamma,
            seed=seed,
            device="cpu",
            verbose=0,
            policy_kwargs=recipe.sb3_policy_kwargs(),
            **recipe.algorithm_kwargs,
        )
    remaining = recipe.timesteps - model.num_timesteps

    def report(steps: int, rate: float) -> None:
        print(f"  seed {seed}: checkpoint at {steps:,} steps ({rate:.0f} steps/s)", flush=True)

    callback = Checkpoints(
        run_dir / "checkpoints",
        max(recipe.timesteps // max(n_checkpoints, 1), 1),
        "step",
        time.time() + time_limit_s,
        report=None if progress_bar else report,  # a log without a progress bar still shows progress
    )
    started = time.perf_counter()
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=callback, reset_num_timesteps=False, progress_bar=progress_bar)
    save_expert(model, run_dir / "checkpoints" / f"step_{model.num_timesteps:09d}.zip")
    if isinstance(model, OffPolicyAlgorithm):
        if callback.stopped_by_deadline:
            # SB3's own (pickled) format: a local training file beside the checkpoints, never shipped.
            model.save_replay_buffer(buffer_path)
        else:
            buffer_path.unlink(missing_ok=True)  # done: the buffer (up to GBs) is not needed any more
    if callback.stopped_by_deadline:
        print(f"  seed {seed}: stopped by the time limit at {model.num_timesteps:,} steps; rerun to continue")
    save_expert(model, final)
    (run_dir / "training.json").write_text(
        json.dumps(
            {
                "algorithm": recipe.algorithm,
                "timesteps": int(model.num_timesteps),
                "wall_s": float(previous.get("wall_s", 0.0)) + time.perf_counter() - started,
                "stopped_by_time_limit": callback.stopped_by_deadline,
            },
            indent=2,
        )
    )
    venv.close()
    return final


def _training_record(run_dir: Path) -> dict[str, Any]:
    """What the last run of this seed wrote (steps, wall time summed over resumes, time-limited)."""
    path = run_dir / "training.json"
    return dict(json.loads(path.read_text())) if path.is_file() else {}


def copy_expert(source: Path, target: Path) -> None:
    """Copy a model and its observation statistics (if any) to ``target`` and beside it."""
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(source.read_bytes())
    stats = normalization_path(source)
    if stats.is_file():
        normalization_path(target).write_bytes(stats.read_bytes())


def quick_recipe(env_id: str, timesteps: int, n_envs: int = 4) -> ExpertRecipe:
    """PPO with SB3's defaults, observation and reward normalisation, and a rollout sized to the
    budget: a small expert in minutes (the demos) or seconds (the tests). The shipped experts use
    each environment's own recipe (``data/expert_hyperparams.toml``)."""
    n_steps = max(64, min(2048, timesteps // (n_envs * 2)))
    return ExpertRecipe(
        env_id=env_id, algorithm="ppo", timesteps=timesteps, reference_timesteps=timesteps, n_envs=n_envs,
        normalize_observations=True, normalize_reward=True, gamma=0.99,
        source="SB3 defaults, rollout sized to the budget", notes="a quick expert for demos and tests",
        paper_expert_scores=(),
        algorithm_kwargs={"n_steps": n_steps, "batch_size": min(64, n_steps * n_envs)},
    )  # fmt: skip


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
    """Train a quick expert (``quick_recipe``) the one way experts are trained (``train_seed``) and
    put it where the oracle loads it.

    Returns:
        The path of the final expert, ``<expert_dir>/<env_id>/ppo_seed<seed>.zip``; its checkpoints
        go to ``<expert_dir>/<env_id>/checkpoints/``, the training run to ``<expert_dir>/.training/``.
    """
    recipe = quick_recipe(env_id, timesteps, n_envs)
    run_dir = expert_dir / ".training" / env_id / f"seed{seed}"
    final = train_seed(recipe, seed, run_dir, math.inf, progress_bar, n_checkpoints)
    env_dir = expert_dir / env_id
    for checkpoint in sorted((run_dir / "checkpoints").glob("step_*.zip")):
        copy_expert(checkpoint, env_dir / "checkpoints" / f"seed{seed}_{checkpoint.name}")
    path = env_dir / f"ppo_seed{seed}.zip"
    copy_expert(final, path)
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
