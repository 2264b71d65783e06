"""Per-environment expert training settings, kept as data in ``data/expert_hyperparams.toml``.

Each table cites its source (RL Baselines3 Zoo, the paper's appendix B, the authors' RL Zoo fork)
and says where and why it deviates.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch.nn as nn

RECIPES_PATH = Path(__file__).parent / "data" / "expert_hyperparams.toml"
_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


@dataclass(frozen=True)
class ExpertRecipe:
    """How to train the experts of one environment."""

    env_id: str
    algorithm: str
    timesteps: int
    reference_timesteps: int
    n_envs: int
    normalize_observations: bool
    normalize_reward: bool
    gamma: float
    source: str
    notes: str
    paper_expert_scores: tuple[float, ...]
    algorithm_kwargs: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)

    def sb3_policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` with the activation name turned into its torch class."""
        kwargs = dict(self.policy_kwargs)
        if "activation_fn" in kwargs:
            kwargs["activation_fn"] = _ACTIVATIONS[kwargs["activation_fn"]]
        return kwargs


def load_recipes(path: Path = RECIPES_PATH) -> dict[str, ExpertRecipe]:
    with path.open("rb") as file:
        tables = tomllib.load(file)
    recipes = {}
    for env_id, table in tables.items():
        recipes[env_id] = ExpertRecipe(
            env_id=env_id,
            algorithm=table["algorithm"],
            timesteps=int(table["timesteps"]),
            reference_timesteps=int(table["reference_timesteps"]),
            n_envs=int(table["n_envs"]),
            normalize_observations=bool(table["normalize_observations"]),
            normalize_reward=bool(table["normalize_reward"]),
            gamma=float(table["gamma"]),
            source=table["source"],
            notes=table.get("notes", ""),
            paper_expert_scores=tuple(table.get("paper_expert_scores", ())),
            algorithm_kwargs=dict(table.get("algorithm_kwargs", {})),
            policy_kwargs=dict(table.get("policy_kwargs", {})),
        )
    return recipes
