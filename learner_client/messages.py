"""What the learner's two processes send each other, and the reward-model file both read.

Agent process -> feedback process: ``NewSegment`` (each recorded segment), ``StepReached`` (where
training is), ``Stop``. Feedback process -> agent process: ``Ready`` (its Zenoh session is open),
``ModelMessage`` (each newly trained set of reward models), ``FeedbackStats`` (its counters, the
latest training round's losses and the type choices since the last ``FeedbackStats``: ``TypeChoiceMade``)
and ``Finished`` (its last message). They are pickled through ``multiprocessing`` pipes on this machine
only; nothing pickled ever crosses the network.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.files import save_npz
from learner_client.reward.joint import JointReward, RewardSnapshot
from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
from learner_client.segments import RecordedSegment
from protocol import FeedbackType


@dataclass(frozen=True)
class NewSegment:
    """A segment the agent recorded (a candidate for queries, or held out)."""

    recorded: RecordedSegment


@dataclass(frozen=True)
class StepReached:
    """The agent has taken ``step`` environment steps (the schedule asks for feedback by it)."""

    step: int


@dataclass(frozen=True)
class Stop:
    """Finish: no new queries, take in the answers still arriving, send the last counters."""


@dataclass(frozen=True)
class Ready:
    """The feedback process is up (its Zenoh session is open)."""


@dataclass(frozen=True)
class Finished:
    """The feedback process's last message."""


@dataclass(frozen=True)
class EncoderSpec:
    """What the child needs to build the same feature encoder as the agent's process."""

    obs_shape: tuple[int, ...]
    action_dim: int
    discrete_actions: int | None

    def build(self) -> FeatureEncoder:
        return FeatureEncoder(self.obs_shape, self.action_dim, self.discrete_actions)


@dataclass(frozen=True)
class ModelMessage:
    """A newly trained set of reward models, child -> agent."""

    version: int
    trained: tuple[FeedbackType, ...]
    net_config: RewardNetConfig
    input_dim: int
    states: tuple[dict[str, np.ndarray], ...]
    """One ``MaskedMLP`` state dict per trained type, as numpy arrays."""
    encoder: dict[str, np.ndarray]
    stats_mean: np.ndarray
    """Each trained type's mean prediction on recent agent behaviour (standardisation start)."""
    stats_var: np.ndarray
    stats_count: float
    gates: tuple[float, ...] | None = None
    """Each trained type's weight from its validation quality (None: all alike)."""
    level: float | None = None
    """The survival shift learnt for these models (``reward/level.py``; None: not learnt)."""


@dataclass(frozen=True)
class TypeChoiceMade:
    """One query's feedback type as the planner chose it, and what the choice weighed (types by name).

    Attributes:
        step: the agent's step the query was planned at.
        chosen: the type asked for.
        items: items in the query.
        reason: why it (``selection.TypeDecision.reason``: highest score, untrained first, in turn, drawn).
        uncertainties: each available type's uncertainty, in units of its own running std (inf: no model yet).
        weights: what multiplied each uncertainty in its score (its gate over its cost; under mix, its
            draw probability; none under round robin and random).
        scores: uncertainty x weight (the uncertainty choice: the highest is chosen).
        progress: the part of each weight that is the type's progress factor (``--type-progress``).
    """

    step: int
    chosen: str
    items: int
    reason: str
    uncertainties: dict[str, float] = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    progress: dict[str, float] = field(default_factory=dict)


@dataclass
class FeedbackStats:
    """The child's counters, child -> agent, for logging and the summary."""

    counts: dict[str, int] = field(default_factory=dict)
    unlabelled: dict[str, int] = field(default_factory=dict)
    asked_items: int = 0
    asked_per_type: dict[str, int] = field(default_factory=dict)
    in_flight: int = 0
    sent: int = 0
    answered: int = 0
    failed_queries: int = 0
    retries: int = 0
    shared: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    correlation: dict[str, float] = field(default_factory=dict)
    quality: dict[str, float] = field(default_factory=dict)
    """Each trained type's agreement with the feedback it did not train on (``validation.py``)."""
    version: int = 0
    rounds: int = 0
    rejected: int = 0
    planning_s: float = 0.0
    """Time the planner spent choosing types and segments and building queries."""
    cpu_s: float = 0.0
    """CPU time of the feedback process so far, all its threads."""
    training_cpu_s: float = 0.0
    """CPU time of its reward-training thread."""
    planning_cpu_s: float = 0.0
    """CPU time of its planning thread."""
    chosen: dict[str, int] = field(default_factory=dict)
    """Queries per type as chosen by the planner in this process (a resumed run counts from 0)."""
    choices: tuple[TypeChoiceMade, ...] = ()
    """The type choices made since the previous ``FeedbackStats`` (the agent's side keeps them all)."""
    train_loss: dict[str, float] = field(default_factory=dict)
    """Each type's mean training loss over the last epoch of the latest training round."""
    validation_loss: dict[str, float] = field(default_factory=dict)
    """Each type's best loss on its held-out items in the latest round (types with enough items)."""
    epochs: dict[str, int] = field(default_factory=dict)
    """Epochs each type trained in the latest round."""
    level_sources: dict[str, float] = field(default_factory=dict)
    """Each type's own fit of the learnt shift in the latest round (``--learn-shift``; types that identify it)."""
    round_seconds: float = 0.0
    """Wall time of the latest training round."""


def save_model_message(message: ModelMessage, path: Path) -> None:
    """Write a ``ModelMessage`` as a plain ``.npz`` (no pickle), beside the agent's checkpoint."""
    arrays: dict[str, Any] = {
        "meta": np.array(
            json.dumps(
                {
                    "version": message.version,
                    "trained": [t.value for t in message.trained],
                    "net_config": asdict(message.net_config),
                    "input_dim": message.input_dim,
                    "stats_count": message.stats_count,
                    "gates": None if message.gates is None else list(message.gates),
                    "level": message.level,
                }
            )
        ),
        "stats_mean": message.stats_mean,
        "stats_var": message.stats_var,
        **{f"encoder.{k}": v for k, v in message.encoder.items()},
        **{f"model{i}.{k}": v for i, state in enumerate(message.states) for k, v in state.items()},
    }
    save_npz(path, **arrays)


def load_model_message(path: Path) -> ModelMessage:
    """Read what ``save_model_message`` wrote."""
    with np.load(path, allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        config = meta["net_config"]
        states = []
        for i in range(len(meta["trained"])):
            prefix = f"model{i}."
            states.append({k[len(prefix) :]: np.array(data[k]) for k in data.files if k.startswith(prefix)})
        return ModelMessage(
            version=int(meta["version"]),
            trained=tuple(FeedbackType(t) for t in meta["trained"]),
            net_config=RewardNetConfig(
                hidden=tuple(config["hidden"]), n_masks=config["n_masks"], scale=config["scale"], seed=config["seed"]
            ),
            input_dim=int(meta["input_dim"]),
            states=tuple(states),
            encoder={k.split(".", 1)[1]: np.array(data[k]) for k in data.files if k.startswith("encoder.")},
            stats_mean=np.array(data["stats_mean"]),
            stats_var=np.array(data["stats_var"]),
            stats_count=float(meta["stats_count"]),
            gates=None if meta.get("gates") is None else tuple(float(g) for g in meta["gates"]),
            level=None if meta.get("level") is None else float(meta["level"]),
        )


def snapshot_from(message: ModelMessage, spec: EncoderSpec) -> RewardSnapshot:
    """Rebuild the stacked reward module of a ``ModelMessage``."""
    models = []
    for state in message.states:
        model = MaskedMLP(message.input_dim, message.net_config)
        model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
        models.append(model)
    encoder = spec.build()
    encoder.load_state(message.encoder)
    return RewardSnapshot(message.version, TypedRewardNet(models).eval(), encoder, message.trained, message.gates,
                          message.level)  # fmt: skip


def publish_message(joint_reward: JointReward, message: ModelMessage, spec: EncoderSpec) -> None:
    """Score with ``message``'s models from now on, standardised by the statistics they were trained
    with (a published model, a resumed run's, or a finished run's replayed)."""
    joint_reward.publish_with_stats(
        snapshot_from(message, spec), message.stats_mean, message.stats_var, message.stats_count
    )


ToFeedback = NewSegment | StepReached | Stop
"""What the agent's process sends."""
FromFeedback = Ready | ModelMessage | FeedbackStats | Finished
"""What the feedback process sends."""
