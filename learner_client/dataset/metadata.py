"""The run's metadata tables: the run itself (environment, settings, seeds, versions: one row), its
queries (status, answerer, latency: one row each) and its answerers' statuses (the teacher's
settings and rating bins as each answerer reported them: one row per time the learner read one)."""

from __future__ import annotations

import importlib.metadata
import platform
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pyarrow as pa

from common.settings import field_docs
from learner_client.config import LearnerConfig
from learner_client.dataset.columns import FORMAT_VERSION, Column, plain, table
from learner_client.feedback.records import LAYOUT_VERSION, LoggedQuery, SeenStatus
from protocol import SCHEMA_VERSION
from simulation.registry import spec_of
from simulation.simulators import Simulator

VERSIONED = (
    "multi-feedback-rlhf",
    "gymnasium",
    "mujoco",
    "highway-env",
    "metaworld",
    "stable-baselines3",
    "torch",
    "numpy",
)
"""Distributions whose versions (at export time) ``run.parquet`` names."""


@dataclass(frozen=True)
class RunFacts:
    """What ``run.parquet`` says beside the environment's own facts.

    Attributes:
        run_dir: the run directory exported.
        env_id: its environment.
        config: ``config.json`` (the learner's settings; empty if the run has none).
        summary: ``summary.json`` (empty if the run has not finished once).
        gamma: the discount of ``segments.true_discounted_return``.
        gamma_source: where ``gamma`` comes from.
        replayed: whether segments the learner did not record were replayed for their true rewards.
        exported_at: Unix time (s).
    """

    run_dir: Path
    env_id: str
    config: Mapping[str, object]
    summary: Mapping[str, object]
    gamma: float
    gamma_source: str
    replayed: bool
    exported_at: float


def queries_table(log: list[LoggedQuery]) -> pa.Table:
    """``queries.parquet``: every query the run logged, answered or not."""

    def column(name: str, values: list[object], kind: pa.DataType, description: str) -> Column:
        return Column(name, pa.array(values, kind), description)

    columns = [
        column("query_id", [q.query_id for q in log], pa.string(), "chosen by the learner (unique per asker)"),
        column("feedback_type", [q.feedback_type.value for q in log], pa.string(), "what was asked"),
        column("items", [q.items for q in log], pa.int64(), "segments, pairs or start states asked about"),
        column(
            "origin",
            [q.origin.value for q in log],
            pa.string(),
            "own: asked by this run; shared: another learner's, seen on feedback/*",
        ),
        column("status", [q.status.value for q in log], pa.string(), "answered, pending (never answered) or failed"),
        column("attempts", [q.attempts for q in log], pa.int64(), "asks that got no answer (each retried)"),
        column("created_at", [q.created_at for q in log], pa.float64(), "Unix time (s) it was first logged"),
        column("answered_at", [q.answered_at for q in log], pa.float64(), "Unix time (s) its answer was stored"),
        column("answerer", [q.answerer for q in log], pa.string(), "who answered it"),
        column(
            "latency_s",
            [q.latency_s for q in log],
            pa.float64(),
            "seconds from the ask to its answer (shared: the answerer's own time)",
        ),
        column("error", [q.error for q in log], pa.string(), "why its last ask got no answer"),
    ]
    return table("queries", columns)


def answerers_table(statuses: list[SeenStatus]) -> pa.Table:
    """``answerers.parquet``: each status the learner read, its details one column each (the
    oracle's: beta, teacher_seed, equal_fraction, gamma, rating_edges, experts...)."""
    fixed = [
        Column("answerer", pa.array([s.status.answerer for s in statuses], pa.string()), "the answerer's id"),
        Column("seen_at", pa.array([s.seen_at for s in statuses], pa.float64()), "Unix time (s) the learner read it"),
        Column("env_id", pa.array([s.status.env_id for s in statuses], pa.string()), "the environment it answers for"),
        Column(
            "feedback_types",
            pa.array([[t.value for t in s.status.feedback_types] for s in statuses], pa.list_(pa.string())),
            "the types it serves",
        ),
        Column(
            "started_at", pa.array([s.status.started_at for s in statuses], pa.float64()), "Unix time (s) it started"
        ),
    ]
    names = {c.name for c in fixed}
    keys = list(dict.fromkeys(k for s in statuses for k in s.status.details))
    details = [
        Column(
            f"details_{key}" if key in names else key,
            plain([s.status.details.get(key) for s in statuses]),
            f"the answerer's status detail {key!r} (maps as JSON)",
        )
        for key in keys
    ]
    return table("answerers", [*fixed, *details])


def run_table(facts: RunFacts, sim: Simulator) -> pa.Table:
    """``run.parquet``: one row, the run's environment, settings, seeds and versions."""
    docs = field_docs(LearnerConfig)
    entries: list[tuple[str, object, str]] = [
        ("format_version", FORMAT_VERSION, "version of this export's layout (docs/data.md)"),
        ("exported_at", facts.exported_at, "Unix time (s) of the export"),
        ("run_dir", str(facts.run_dir), "the run directory exported"),
        ("database_layout", LAYOUT_VERSION, "layout of its feedback.sqlite (brought up to date when read)"),
        ("protocol_schema_version", SCHEMA_VERSION, "the feedback protocol's message schema"),
        *_environment(facts.env_id, sim),
        ("gamma", facts.gamma, "the discount of segments.true_discounted_return"),
        ("gamma_source", facts.gamma_source, "given, answerer_status (the oracle's), expert_recipe or default"),
        ("replayed", facts.replayed, "segments the learner did not record were replayed for their true rewards"),
        *((f"version_{name}", _version(name), f"{name} at export time") for name in VERSIONED),
        ("version_python", platform.python_version(), "Python at export time"),
        *((f"config_{key}", value, docs.get(key, "learner setting")) for key, value in facts.config.items()),
        *((f"summary_{key}", value, "from the run's summary.json") for key, value in facts.summary.items()),
    ]
    return table("run", [Column(name, plain([value]), description) for name, value, description in entries])


def _environment(env_id: str, sim: Simulator) -> list[tuple[str, object, str]]:
    """The environment's facts, from its registry entry and its simulator's spaces."""
    spec = spec_of(env_id)
    try:
        _, name, version = gym.envs.registration.parse_env_id(spec.gym_id or env_id)
    except gym.error.Error:  # not a gymnasium-style id (a module:Class environment)
        name, version = env_id, None
    obs_space, act_space = sim.observation_space, sim.action_space
    discrete = act_space.n if isinstance(act_space, gym.spaces.Discrete) else None
    box = act_space if isinstance(act_space, gym.spaces.Box) else None
    return [
        ("env_id", env_id, "the environment, as every message names it"),
        ("env_name", name, "its name without the version"),
        ("env_version", version, "its version (the -vN of its id)"),
        ("env_backend", spec.backend.value, "how its simulator restores exact states"),
        ("env_goal", spec.goal, "what good behaviour is, as shown to people who label"),
        ("max_episode_steps", sim.max_episode_steps, "its time limit (null: the environment ends episodes itself)"),
        ("observation_shape", list(obs_space.shape or ()), "obs_shape"),
        ("observation_low", _bound(getattr(obs_space, "low", None)), "the observation space's lower bounds"),
        ("observation_high", _bound(getattr(obs_space, "high", None)), "the observation space's upper bounds"),
        ("action_shape", list(act_space.shape or ()), "act_shape (() for discrete actions)"),
        ("action_n", None if discrete is None else int(discrete), "the number of discrete actions (null: continuous)"),
        ("action_low", None if box is None else _bound(box.low), "the action space's lower bounds"),
        ("action_high", None if box is None else _bound(box.high), "the action space's upper bounds"),
    ]


def _bound(values: object) -> list[float] | None:
    return None if values is None else np.asarray(values, dtype=np.float64).reshape(-1).tolist()


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None
