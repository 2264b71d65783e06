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


def evaluate_run(run_dir: Path, episodes: int = 10, deterministic: bool = True) -> PolicyEvaluation:
    """Play the run's saved policy on the true reward and write ``evaluation.json`` beside it.

    Raises:
        FileNotFoundError: the run directory holds no ``agent.zip`` or ``config.json``.
        ValueError: ``episodes`` < 1.
    """
    import gymnasium as gym

    from learner_client.agent.run import ALGORITHMS
    from simulation.simulators import make_simulator

    if episodes < 1:
        raise ValueError(f"evaluate at least one episode, got {episodes}")
    checkpoint, config_file = run_dir / "agent.zip", run_dir / "config.json"
    for path in (checkpoint, config_file):
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist: is {run_dir} a learner run?")
    config = json.loads(config_file.read_text())
    algorithm = ALGORITHMS[config["algorithm"]]
    model = algorithm.load(checkpoint, device="cpu")
    normalise = observation_normaliser(run_dir / "normalization.npz")
    sim = make_simulator(config["env_id"])  # the simulator the agent trained in, time limit included
    discrete = isinstance(sim.action_space, gym.spaces.Discrete)

    def as_env_action(action: np.ndarray) -> np.ndarray:  # as RecordingEnv hands actions to the simulator
        return np.asarray(action, np.int64).reshape(()) if discrete else np.asarray(action, np.float64)

    returns, lengths = [], []
    try:
        for episode in range(episodes):
            obs = sim.reset(seed=EVALUATION_SEED + episode)
            total, length, done = 0.0, 0, False
            while not done:
                action, _ = model.predict(normalise(obs.astype(np.float32)), deterministic=deterministic)
                obs, reward, terminated, truncated = sim.step(as_env_action(action))
                total, length, done = total + float(reward), length + 1, terminated or truncated
            returns.append(total)
            lengths.append(length)
    finally:
        sim.close()
    result = PolicyEvaluation(config["env_id"], int(model.num_timesteps), episodes, deterministic, tuple(returns),
                              tuple(lengths))  # fmt: skip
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
