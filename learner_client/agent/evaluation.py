"""A finished run's policy on the environment's true reward, as the field reports it.

``learner-client evaluate --run-dir D`` loads ``D/agent.zip`` (and the observation normalisation
saved beside it), plays ``--episodes`` full episodes with the deterministic policy on fresh
environments seeded apart from training's, and writes ``D/evaluation.json``. The same evaluation
serves the learned-reward runs and the true-reward baseline, so their numbers compare.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

EVALUATION_FILE = "evaluation.json"
EVALUATION_SEED = 1_000_003
"""Seeds evaluation resets apart from training's (``seed * 1000 + env index``)."""


@dataclass(frozen=True)
class PolicyEvaluation:
    """Undiscounted true returns of ``episodes`` episodes of a run's final policy."""

    env_id: str
    timesteps: int
    episodes: int
    deterministic: bool
    returns: tuple[float, ...]
    lengths: tuple[int, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    def describe(self) -> str:
        mode = "deterministic" if self.deterministic else "stochastic"
        return (
            f"{self.env_id} policy after {self.timesteps:,} steps: true return {self.mean:.1f} ± {self.std:.1f} "
            f"over {self.episodes} {mode} episodes (mean length {np.mean(self.lengths):.0f})"
        )


@dataclass(frozen=True)
class Episode:
    """One played episode: its undiscounted true return, each step's observation and the action
    taken at it (the pair a learned reward scores)."""

    true_return: float
    observations: np.ndarray
    """``(length, *obs_shape)``: the observation each action was taken at, as the simulator gave
    it (not normalised)."""
    actions: np.ndarray
    """``(length, ...)``, as the simulator received them."""

    @property
    def length(self) -> int:
        return len(self.observations)


class SavedPolicy:
    """A finished run's policy, its observation normalisation and the simulator it trained in (time
    limit included), ready to play episodes from evaluation's seeds. Close it (or use ``with``).

    Raises:
        FileNotFoundError: the run directory holds no ``agent.zip`` or ``config.json``.
    """

    def __init__(self, run_dir: Path) -> None:
        import gymnasium as gym

        from learner_client.agent.run import ALGORITHMS
        from simulation.simulators import make_simulator

        checkpoint, config_file = run_dir / "agent.zip", run_dir / "config.json"
        for path in (checkpoint, config_file):
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist: is {run_dir} a learner run?")
        config = json.loads(config_file.read_text())
        self.env_id: str = config["env_id"]
        self.model = ALGORITHMS[config["algorithm"]].load(checkpoint, device="cpu")
        self.normalise = observation_normaliser(run_dir / "normalization.npz")
        self.sim = make_simulator(self.env_id)
        self.discrete = isinstance(self.sim.action_space, gym.spaces.Discrete)

    @property
    def timesteps(self) -> int:
        """Environment steps the policy trained for."""
        return int(self.model.num_timesteps)

    def play(self, episode: int, deterministic: bool = True) -> Episode:
        """Episode number ``episode`` (its reset seed: ``EVALUATION_SEED + episode``; sampled actions
        draw from torch's generator seeded the same, so a stochastic episode replays too)."""
        import torch

        obs = self.sim.reset(seed=EVALUATION_SEED + episode)
        if not deterministic:
            torch.manual_seed(EVALUATION_SEED + episode)
        total, observations, actions, done = 0.0, [], [], False
        while not done:
            action, _ = self.model.predict(self.normalise(obs.astype(np.float32)), deterministic=deterministic)
            observations.append(np.array(obs))  # a copy: a simulator may hand out its own buffer
            actions.append(self._as_env_action(action))
            obs, reward, terminated, truncated = self.sim.step(actions[-1])
            total, done = total + float(reward), terminated or truncated
        return Episode(total, np.stack(observations), np.stack(actions))

    def _as_env_action(self, action: np.ndarray) -> np.ndarray:
        """The action as RecordingEnv hands it to the simulator."""
        return np.asarray(action, np.int64).reshape(()) if self.discrete else np.asarray(action, np.float64)

    def close(self) -> None:
        self.sim.close()

    def __enter__(self) -> SavedPolicy:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()


def evaluate_run(run_dir: Path, episodes: int = 10, deterministic: bool = True) -> PolicyEvaluation:
    """Play the run's saved policy on the true reward and write ``evaluation.json`` beside it.

    Raises:
        FileNotFoundError: the run directory holds no ``agent.zip`` or ``config.json``.
        ValueError: ``episodes`` < 1.
    """
    if episodes < 1:
        raise ValueError(f"evaluate at least one episode, got {episodes}")
    with SavedPolicy(run_dir) as policy:
        played = [policy.play(episode, deterministic) for episode in range(episodes)]
        result = PolicyEvaluation(policy.env_id, policy.timesteps, episodes, deterministic,
                                  tuple(e.true_return for e in played), tuple(e.length for e in played))  # fmt: skip
    (run_dir / EVALUATION_FILE).write_text(json.dumps({**asdict(result), "mean": result.mean, "std": result.std}))
    return result


def observation_normaliser(path: Path) -> Callable[[np.ndarray], np.ndarray]:
    """The policy's observation normalisation as training left it (identity when none was saved):
    VecNormalize's ``clip((obs - mean) / sqrt(var + eps), -10, 10)`` with its defaults."""
    if not path.is_file():
        return lambda obs: obs
    with np.load(path, allow_pickle=False) as data:
        mean, var = data["mean"], data["var"]
    return lambda obs: np.clip((obs - mean) / np.sqrt(var + 1e-8), -10.0, 10.0).astype(np.float32)
