"""Hand-set reward models whose outputs are known exactly, and recorded segments to score."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np
import torch

from learner_client.messages import ModelMessage
from learner_client.reward.joint import JointReward, RewardSnapshot
from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
from learner_client.segments import RecordedSegment
from protocol import Backend, FeedbackType, Segment, SimState

R, C, D, K, S, P = (
    FeedbackType.RATING,
    FeedbackType.COMPARISON,
    FeedbackType.DEMONSTRATION,
    FeedbackType.CORRECTION,
    FeedbackType.DESCRIPTION,
    FeedbackType.DESCRIPTIVE_PREFERENCE,
)
OBS_DIM, ACT_DIM = 3, 2


# --- hand-set reward models ----------------------------------------------------------------------


def linear_model(weights: np.ndarray) -> MaskedMLP:
    """A real Masksembles model whose mask ``m`` scores a feature vector ``x`` as exactly
    ``weights[m] @ x`` (``weights``: ``(n_masks, input_dim)``)."""
    n_masks, dim = weights.shape
    model = MaskedMLP(dim, RewardNetConfig(hidden=(2 * n_masks,), n_masks=n_masks, scale=1.0))
    signs = np.tile([1.0, -1.0], n_masks)
    hidden, out = model.layers
    with torch.no_grad():
        # Units 2m and 2m + 1 are relu(w_m x) and relu(-w_m x): the output, their difference, is w_m x.
        hidden.weight.copy_(torch.from_numpy(np.repeat(weights, 2, axis=0) * signs[:, None]))  # type: ignore[operator]
        hidden.bias.zero_()  # type: ignore[operator]
        out.weight.copy_(torch.from_numpy(signs)[None])  # type: ignore[operator]
        out.bias.zero_()  # type: ignore[operator]
        masks = np.repeat(np.eye(n_masks), 2, axis=1)[:, None, :]  # mask m keeps its own two units
        model.get_buffer("mask0").copy_(torch.from_numpy(masks))
    return model


def linear_snapshot(
    weights: Mapping[FeedbackType, Sequence[Sequence[float]] | np.ndarray],
    obs_dim: int = OBS_DIM,
    action_dim: int = ACT_DIM,
    version: int = 1,
) -> RewardSnapshot:
    """A snapshot of hand-set types (see ``linear_model``) over raw features (mean 0, std 1)."""
    encoder = FeatureEncoder((obs_dim,), action_dim, None)
    net = TypedRewardNet([linear_model(np.asarray(w, dtype=np.float64)) for w in weights.values()]).eval()
    return RewardSnapshot(version, net, encoder, tuple(weights))


def exact_joint_reward(snapshot: RewardSnapshot) -> JointReward:
    """A joint reward over ``snapshot`` standardised by mean 0 and variance 1, with so much weight
    that scoring barely moves them: it returns the models' own outputs (to float32 precision), with
    no shift."""
    joint_reward = JointReward(shift=0.0)
    n = len(snapshot.trained)
    joint_reward.publish_with_stats(snapshot, np.zeros(n), np.ones(n), count=1e15)
    return joint_reward


def on_feature(
    coefficients: Sequence[float] | np.ndarray, feature: int = 0, dim: int = OBS_DIM + ACT_DIM
) -> np.ndarray:
    """Weights under which mask ``m`` scores ``coefficients[m] * x[feature]``."""
    weights = np.zeros((len(coefficients), dim))
    weights[:, feature] = coefficients
    return weights


def recorded(observations: np.ndarray, actions: np.ndarray | None = None, step: int = 0) -> RecordedSegment:
    """A recorded segment of given observations ``(T, OBS_DIM)`` (zero actions by default)."""
    observations = np.asarray(observations, dtype=np.float64)
    if actions is None:
        actions = np.zeros((len(observations), ACT_DIM))
    start = SimState(Backend.MUJOCO, elapsed_steps=step, physics=np.zeros(4))
    return RecordedSegment(Segment(observations, actions, start), np.zeros(len(observations)), step)


def constant(values: Sequence[float], length: int = 5) -> list[RecordedSegment]:
    """One segment per value, whose first observation feature is that value at every step."""
    segments = []
    for i, value in enumerate(values):
        observations = np.zeros((length, OBS_DIM))
        observations[:, 0] = value
        observations[:, 1] = i  # makes each segment distinct elsewhere too
        segments.append(recorded(observations, step=i))
    return segments


def hopper_models(standardised_from: float = 0.0) -> ModelMessage:
    """Two small random reward models (comparison, description) of Hopper's (11 + 3)-wide pairs, as a run saves
    them, standardised as if their running mean were ``standardised_from`` (high: every step below the clip)."""
    config = RewardNetConfig(hidden=(16, 8), seed=3)
    nets = [MaskedMLP(14, replace(config, seed=3 + i)) for i in range(2)]
    return ModelMessage(
        version=5, trained=(FeedbackType.COMPARISON, FeedbackType.DESCRIPTION), net_config=config, input_dim=14,
        states=tuple({k: v.numpy().copy() for k, v in net.state_dict().items()} for net in nets),
        encoder={"mean": np.zeros(14, np.float32), "std": np.ones(14, np.float32)},
        stats_mean=np.full(2, standardised_from), stats_var=np.full(2, 0.01), stats_count=100.0, gates=(0.9, 0.4),
    )  # fmt: skip
