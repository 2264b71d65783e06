"""The reward models a run scores with, saved beside the agent's checkpoint and read back."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from learner_client.messages import EncoderSpec, ModelMessage, load_model_message, save_model_message, snapshot_from
from learner_client.reward.model import MaskedMLP, RewardNetConfig
from protocol import FeedbackType


def message() -> ModelMessage:
    config = RewardNetConfig(hidden=(16, 8), seed=3)
    models = [MaskedMLP(14, replace(config, seed=3 + i)) for i in range(2)]
    return ModelMessage(
        version=7,
        trained=(FeedbackType.RATING, FeedbackType.DESCRIPTIVE_PREFERENCE),
        net_config=config,
        input_dim=14,
        states=tuple({k: v.numpy().copy() for k, v in m.state_dict().items()} for m in models),
        encoder={"mean": np.linspace(0, 1, 14, dtype=np.float32), "std": np.full(14, 2.0, np.float32)},
        stats_mean=np.array([0.5, -1.0]),
        stats_var=np.array([2.0, 3.0]),
        stats_count=123.0,
    )


def test_a_saved_model_message_reads_back_and_scores_the_same(tmp_path: Path) -> None:
    original = message()
    path = tmp_path / "reward_models.npz"
    save_model_message(original, path)
    save_model_message(original, path)  # overwritten in place, through a partial file
    assert [p.name for p in tmp_path.iterdir()] == ["reward_models.npz"]
    loaded = load_model_message(path)
    assert (loaded.version, loaded.trained, loaded.net_config, loaded.input_dim) == (
        7,
        original.trained,
        original.net_config,
        14,
    )
    assert loaded.stats_count == 123.0
    np.testing.assert_array_equal(loaded.stats_mean, original.stats_mean)
    np.testing.assert_array_equal(loaded.stats_var, original.stats_var)
    spec = EncoderSpec((11,), 3, None)
    observations, actions = np.random.default_rng(0).normal(size=(5, 11)), np.zeros((5, 3))
    a = snapshot_from(original, spec).predict(observations, actions)
    b = snapshot_from(loaded, spec).predict(observations, actions)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, 0.0)


def test_the_validation_gates_travel_with_the_models(tmp_path: Path) -> None:
    path = tmp_path / "reward_models.npz"
    save_model_message(replace(message(), gates=(0.25, 0.0)), path)
    loaded = load_model_message(path)
    assert loaded.gates == (0.25, 0.0)
    assert snapshot_from(loaded, EncoderSpec((11,), 3, None)).gates == (0.25, 0.0)
    save_model_message(message(), path)  # ungated (and files written before gates existed)
    assert load_model_message(path).gates is None


def test_the_learnt_shift_travels_with_the_models(tmp_path: Path) -> None:
    path = tmp_path / "reward_models.npz"
    save_model_message(replace(message(), level=2.75), path)
    loaded = load_model_message(path)
    assert loaded.level == 2.75 and snapshot_from(loaded, EncoderSpec((11,), 3, None)).level == 2.75
    save_model_message(message(), path)  # not learnt (and files written before the level existed)
    assert load_model_message(path).level is None
