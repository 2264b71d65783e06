"""Exported segments as the fields of imitation's trajectories, in plain numpy (imitation is not a
dependency). imitation's ``Trajectory`` holds one more observation than actions: the segment's
observations and then ``next_observation``, the one after its last action. With imitation importable::

    from imitation.data.types import TrajectoryWithRew
    trajectory = TrajectoryWithRew(**trajectory_fields_of(row))

``row`` is one row of ``segments.parquet``: a dict of ``pyarrow``'s ``to_pylist()``, of pandas'
``to_dict("records")``, or a ``datasets`` example.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def trajectory_fields(
    observations: np.ndarray,
    actions: np.ndarray,
    next_observation: np.ndarray,
    rewards: np.ndarray | None = None,
    terminal: bool = False,
) -> dict[str, Any]:
    """The fields of ``imitation.data.types.TrajectoryWithRew`` (of ``Trajectory`` without ``rewards``).

    Args:
        observations: ``(T, *obs_shape)``; ``observations[t]`` is where ``actions[t]`` was taken.
        actions: ``(T, act_dim)`` continuous or ``(T,)`` discrete.
        next_observation: ``obs_shape``, the observation after ``actions[T-1]``.
        rewards: ``(T,)`` the reward of each step (None: no ``rews`` field).
        terminal: whether the last step ended the episode in a terminal state (a time limit is not one).

    Returns:
        ``obs`` ``(T+1, *obs_shape)`` float64, ``acts`` as given, ``infos`` None, ``terminal``, and
        ``rews`` ``(T,)`` float64 when ``rewards`` is given.

    Raises:
        ValueError: the shapes do not fit together (what is wrong is said).
    """
    obs, acts = np.asarray(observations, dtype=np.float64), np.asarray(actions)
    last = np.asarray(next_observation, dtype=np.float64)
    if len(obs) == 0 or len(obs) != len(acts):
        raise ValueError(f"a segment needs one action per observation, at least one: got {len(obs)} and {len(acts)}")
    if last.shape != obs.shape[1:]:
        raise ValueError(f"next_observation has shape {last.shape}, the observations {obs.shape[1:]}")
    fields: dict[str, Any] = {"obs": np.concatenate([obs, last[None]]), "acts": acts, "infos": None,
                              "terminal": bool(terminal)}  # fmt: skip
    if rewards is not None:
        rews = np.asarray(rewards, dtype=np.float64)
        if rews.shape != (len(acts),):
            raise ValueError(f"rewards have shape {rews.shape}, expected ({len(acts)},): one per action")
        fields["rews"] = rews
    return fields


def trajectory_fields_of(row: Mapping[str, Any], *, with_rewards: bool = True) -> dict[str, Any]:
    """One row of ``segments.parquet`` as ``trajectory_fields``: its true rewards as ``rews``
    (``with_rewards=False``: the fields of a ``Trajectory``, for a segment with none).

    Raises:
        ValueError: the row has no next observation (not recorded, and not replayed), or no true
            rewards while ``with_rewards``; the message names the segment.
    """
    name = row.get("segment_id", "segment")
    if row.get("next_observation") is None:
        raise ValueError(f"{name} has no next_observation (true_source {row.get('true_source')}): export with replay")
    rewards = row.get("true_rewards")
    if with_rewards and rewards is None:
        raise ValueError(f"{name} has no true rewards (true_source {row.get('true_source')}); with_rewards=False "
                         "gives a Trajectory's fields")  # fmt: skip
    return trajectory_fields(
        _dense(row["observations"]),
        _dense(row["actions"]),
        _dense(row["next_observation"]),
        _dense(rewards) if with_rewards else None,
        terminal=bool(row.get("terminated")),
    )


def _dense(value: Any) -> np.ndarray:
    """Nested lists, or pandas' object arrays of arrays, as one numeric array."""
    if isinstance(value, np.ndarray) and value.dtype == object:
        return np.stack([_dense(v) for v in value]) if len(value) else np.empty(0)
    return np.asarray(value)
