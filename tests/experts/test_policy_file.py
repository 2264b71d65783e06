"""Experts as plain arrays act exactly as the SB3 models they come from, and load without SB3 files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

from experts.loading import ExpertFiles, ExpertLoadError, ObsNormalization, load_expert
from experts.policy_file import PolicyFile, export_policy
from simulation.registry import make_env


def _model(algorithm: str, env_id: str, activation: type[torch.nn.Module]) -> PPO | SAC:
    env = make_env(env_id)
    kwargs = {"net_arch": [32, 16], "activation_fn": activation}
    if algorithm == "sac":
        return SAC("MlpPolicy", env, policy_kwargs=kwargs, gamma=0.98, device="cpu", seed=1)
    return PPO("MlpPolicy", env, policy_kwargs=kwargs, gamma=0.97, device="cpu", seed=1)


@pytest.mark.parametrize(
    ("algorithm", "env_id", "activation"),
    [
        ("ppo", "Hopper-v5", torch.nn.Tanh),
        ("ppo", "Swimmer-v5", torch.nn.ReLU),
        ("sac", "Hopper-v5", torch.nn.ReLU),
        ("ppo", "merge-v0", torch.nn.Tanh),
    ],
)
def test_the_arrays_act_as_the_model(
    algorithm: str, env_id: str, activation: type[torch.nn.Module], tmp_path: Path
) -> None:
    model = _model(algorithm, env_id, activation)
    shape = model.observation_space.shape
    assert shape is not None
    rng = np.random.default_rng(0)
    normalization = ObsNormalization(rng.normal(size=shape), rng.uniform(0.5, 2, size=shape), 10.0, 1e-8)
    path = tmp_path / f"{algorithm}_seed0.policy.npz"
    export_policy(model, normalization, algorithm).save(path)
    loaded = load_expert(path)
    assert (loaded.name, loaded.algorithm, loaded.gamma) == (f"{algorithm}_seed0", algorithm, model.gamma)
    observations = rng.normal(scale=3.0, size=(64, *shape))
    expected, _ = model.predict(normalization(observations).astype(np.float32), deterministic=True)
    got = loaded.act(observations)
    assert got.shape == expected.shape and got.dtype.kind == expected.dtype.kind
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert path.stat().st_size < 100_000, "weights and normalisation only"


def test_shipped_and_zip_experts_are_found_and_a_zip_wins_a_tie(tmp_path: Path) -> None:
    env_dir = tmp_path / "Hopper-v5"
    model = _model("ppo", "Hopper-v5", torch.nn.Tanh)
    export_policy(model, None, "ppo").save(env_dir / "ppo_seed0.policy.npz")
    export_policy(model, None, "ppo").save(env_dir / "ppo_seed1.policy.npz")
    export_policy(model, None, "ppo").save(env_dir / "checkpoints" / "step_1.policy.npz")
    model.save(env_dir / "ppo_seed1.zip")
    files = ExpertFiles.find(tmp_path, "Hopper-v5")
    assert [p.name for p in files.experts] == ["ppo_seed0.policy.npz", "ppo_seed1.zip"]
    assert [p.name for p in files.checkpoints] == ["step_1.policy.npz"]


def test_a_broken_policy_file_says_what_is_wrong(tmp_path: Path) -> None:
    path = tmp_path / "x.policy.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(ExpertLoadError, match="not a policy file"):
        PolicyFile.load(path)
    np.savez(path, meta=np.array('{"format": "other"}'))
    with pytest.raises(ExpertLoadError, match="format"):
        PolicyFile.load(path)
