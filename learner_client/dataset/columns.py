"""Arrow columns with their descriptions: numpy arrays as nested lists, protocol states and
descriptions as plain columns, and free-form metadata values as whatever Parquet holds plainly."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from protocol import Description, SimState

FLOAT = pa.float64()
"""The value type of float columns (observations, actions and rewards are float64)."""

FORMAT_VERSION = 1
"""Version of the export's layout (in every file's schema metadata, and in ``run.parquet``)."""


@dataclass(frozen=True)
class Column:
    """One column of an exported table; ``description`` goes into the Parquet schema."""

    name: str
    values: pa.Array
    description: str


def table(name: str, columns: Sequence[Column]) -> pa.Table:
    """The columns as a table whose schema says what each column is, and which table it is."""
    fields = [pa.field(c.name, c.values.type, metadata={"description": c.description}) for c in columns]
    schema = pa.schema(fields, metadata={"table": name, "format_version": str(FORMAT_VERSION)})
    return pa.Table.from_arrays([c.values for c in columns], schema=schema)


def nested(arrays: Sequence[np.ndarray | None], ndim: int, value_type: pa.DataType = FLOAT) -> pa.Array:
    """One row per array, as lists nested ``ndim`` deep (a ``(T, d)`` array: ``T`` lists of ``d``
    values); null where the array is None. Built from one flat buffer, not from Python lists."""
    present = [np.asarray(a) for a in arrays if a is not None]
    for array in present:
        if array.ndim != ndim:
            raise ValueError(f"expected arrays of {ndim} dimensions, got one of shape {array.shape}")
    dtype = value_type.to_pandas_dtype()
    flat = np.concatenate([a.reshape(-1) for a in present]) if present else np.empty(0)
    values: pa.Array = pa.array(flat.astype(dtype, copy=False), type=value_type)
    for level in range(ndim - 1, 0, -1):  # inner levels first: every sub-list of every array
        lengths = [np.full(int(np.prod(a.shape[:level])), a.shape[level]) for a in present]
        values = pa.ListArray.from_arrays(_offsets(np.concatenate(lengths) if lengths else []), values)
    outer = [0 if a is None else len(a) for a in arrays]
    return pa.ListArray.from_arrays(_offsets(outer), values, mask=pa.array([a is None for a in arrays], pa.bool_()))


def _offsets(lengths: Sequence[int] | np.ndarray) -> pa.Array:
    return pa.array(np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)]).astype(np.int32), pa.int32())


def ndim_of(arrays: Sequence[np.ndarray | None], default: int) -> int:
    """Dimensions of the first array given (``default`` when there is none): a column's depth."""
    return next((np.asarray(a).ndim for a in arrays if a is not None), default)


def action_type(arrays: Sequence[np.ndarray | None]) -> tuple[int, pa.DataType]:
    """Depth and value type of an actions column: ``(T,)`` int64 discrete or ``(T, act_dim)`` float64."""
    first = next((np.asarray(a) for a in arrays if a is not None), None)
    if first is not None and first.dtype.kind == "i":
        return first.ndim, pa.int64()
    return (2 if first is None else first.ndim), pa.float64()


def start_columns(starts: Sequence[SimState | None], prefix: str = "start_") -> list[Column]:
    """A start state's fields (``protocol.SimState``) as columns; null where a backend has no such field."""

    def arrays(name: str) -> list[np.ndarray | None]:
        return [None if s is None else getattr(s, name) for s in starts]

    def scalars(name: str) -> pa.Array:
        return pa.array([None if s is None else getattr(s, name) for s in starts], pa.int64())

    return [
        Column(
            f"{prefix}backend",
            pa.array([None if s is None else s.backend.value for s in starts], pa.string()),
            "how the start state restores a simulator: mujoco, metaworld or highway",
        ),
        Column(f"{prefix}elapsed_steps", scalars("elapsed_steps"), "steps since the episode's reset at the start"),
        Column(
            f"{prefix}physics",
            nested(arrays("physics"), 1),
            "(n,) MuJoCo mjSTATE_INTEGRATION state, then derived fields (mujoco, metaworld)",
        ),
        Column(f"{prefix}prev_obs", nested(arrays("prev_obs"), 1), "Meta-World's previous-frame observation"),
        Column(f"{prefix}path_length", scalars("path_length"), "Meta-World's curr_path_length"),
        Column(f"{prefix}task", nested(arrays("task"), 1), "Meta-World's task vector (object and goal positions)"),
        Column(f"{prefix}reset_seed", scalars("reset_seed"), "the seed of the episode's reset (highway)"),
        Column(
            f"{prefix}action_history",
            nested(arrays("action_history"), 1, pa.int64()),
            "the discrete actions since that reset (highway)",
        ),
    ]


def description_columns(descriptions: Sequence[Description | None], prefix: str, obs_ndim: int) -> list[Column]:
    """A ``protocol.Description`` (one row per cluster its pairs fall in) as list columns."""

    def arrays(name: str) -> list[np.ndarray | None]:
        return [None if d is None else getattr(d, name) for d in descriptions]

    actions = arrays("mean_actions")
    return [
        Column(
            f"{prefix}reward",
            pa.array([None if d is None else d.reward for d in descriptions], pa.float64()),
            "the region's judged per-step reward: the mean over its pairs of their cluster's reward",
        ),
        Column(
            f"{prefix}assignments",
            nested(arrays("assignments"), 1, pa.int64()),
            "(T,) the cluster id of each (observation, action) pair",
        ),
        Column(
            f"{prefix}cluster_ids",
            nested(arrays("cluster_ids"), 1, pa.int64()),
            "(k,) the distinct cluster ids, ascending (meaningful within one reply only)",
        ),
        Column(f"{prefix}cluster_rewards", nested(arrays("rewards"), 1), "(k,) each cluster's judged per-step reward"),
        Column(
            f"{prefix}cluster_sizes",
            nested(arrays("sizes"), 1, pa.int64()),
            "(k,) each cluster's members when it was described",
        ),
        Column(
            f"{prefix}cluster_mean_observations",
            nested(arrays("mean_observations"), 1 + obs_ndim),
            "(k, *obs_shape) each cluster's mean raw observation",
        ),
        Column(
            f"{prefix}cluster_mean_actions",
            nested(actions, ndim_of(actions, 2)),
            "(k, act_dim) each cluster's mean action ((k,), the mean index, for discrete actions)",
        ),
    ]


def plain(values: Sequence[object]) -> pa.Array:
    """Free-form values (status details, config fields) as a column: numbers, strings and lists of
    them as they are; maps, and anything mixed, as JSON text (an empty map has no Parquet type)."""
    plain_values = [_python(v) for v in values]
    if not any(isinstance(v, dict) or (isinstance(v, list) and _has_map(v)) for v in plain_values):
        try:
            return pa.array(plain_values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            pass
    return pa.array([None if v is None else json.dumps(v) for v in plain_values], pa.string())


def _python(value: object) -> object:
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return [_python(v) for v in value]
    return value


def _has_map(values: list[object]) -> bool:
    return any(isinstance(v, dict) or (isinstance(v, list) and _has_map(v)) for v in values)
