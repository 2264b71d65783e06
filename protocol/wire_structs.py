"""The wire layout of the hot messages as msgspec Structs: valid messages decoded and type-checked in C.

``codec.decode`` tries this path first and falls back to its own checking decoder whenever it
raises, so this path only has to accept what is valid; the checking decoder stays the one that
says what is wrong. Each Struct mirrors one map of ``docs/protocol.md`` (same field names,
required and optional fields, no unknown fields). Field values then go through the message
classes' constructors, so every semantic check (finite values, shapes that match each other,
ranges, ids) runs exactly once, in one place.

Why: a query or reply decoded field by field in Python cost 40-300 µs in the latency bench, on
a service round trip of about 10 ms whose Zenoh share is ~0.5 ms (bench/results/oracle_latency.md).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from protocol.arrays import WIRE_DTYPES
from protocol.errors import ErrorCode
from protocol.limits import MAX_ARRAY_DIMS, MAX_ITEMS
from protocol.messages import (
    SCHEMA_VERSIONS,
    Backend,
    ComparisonQuery,
    ComparisonReply,
    Correction,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    Description,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreference,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    ErrorReply,
    FeedbackRecord,
    Message,
    Preference,
    RatingQuery,
    RatingReply,
    Segment,
    SimState,
    check_schema_version,
)

UNSET = msgspec.UNSET
_Unset = msgspec.UnsetType
USABLE = sys.byteorder == "little"
"""Arrays are read in place, which needs a little-endian host; elsewhere the checking decoder runs."""


class _Map(msgspec.Struct, forbid_unknown_fields=True, gc=False, kw_only=True):
    """A map with exactly these fields (optional ones default to UNSET, never to nil)."""


class WireArray(_Map):
    dtype: Literal["<f4", "<f8", "<i4", "<i8"]  # WIRE_DTYPES' keys (a test holds them equal)
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=MAX_ARRAY_DIMS)]
    data: bytes


class WireSimState(_Map):
    backend: Backend
    elapsed_steps: int
    physics: WireArray | _Unset = UNSET
    prev_obs: WireArray | _Unset = UNSET
    action_history: WireArray | _Unset = UNSET
    task: WireArray | _Unset = UNSET
    path_length: int | _Unset = UNSET
    reset_seed: int | _Unset = UNSET


class WireSegment(_Map):
    observations: WireArray
    actions: WireArray
    start: WireSimState


class WireDescription(_Map):
    assignments: WireArray
    cluster_ids: WireArray
    mean_observations: WireArray
    mean_actions: WireArray
    rewards: WireArray
    sizes: WireArray


class WireCorrection(_Map):
    segment: WireSegment | None


class WireDescriptivePreference(_Map):
    preference: Preference
    first: WireDescription
    second: WireDescription
    first_cluster: int | _Unset = UNSET
    second_cluster: int | _Unset = UNSET


_Pair = tuple[WireSegment, WireSegment]


class _Message(_Map, tag_field="kind"):
    schema: int | _Unset = UNSET
    """On the outermost map only: the query and reply inside a record carry none."""


class _WireQuery(_Message, kw_only=True):
    query_id: Any  # ids are checked by the message constructors, as in the checking decoder
    env_id: Any


class WireRatingQuery(_WireQuery, tag="rating.query", kw_only=True):
    segments: Annotated[list[WireSegment], msgspec.Meta(max_length=MAX_ITEMS)]


class WireComparisonQuery(_WireQuery, tag="comparison.query", kw_only=True):
    pairs: Annotated[list[_Pair], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDemonstrationQuery(_WireQuery, tag="demonstration.query", kw_only=True):
    starts: Annotated[list[WireSimState], msgspec.Meta(max_length=MAX_ITEMS)]
    horizon: int


class WireCorrectionQuery(_WireQuery, tag="correction.query", kw_only=True):
    segments: Annotated[list[WireSegment], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDescriptionQuery(_WireQuery, tag="description.query", kw_only=True):
    segments: Annotated[list[WireSegment], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDescriptivePreferenceQuery(_WireQuery, tag="descriptive_preference.query", kw_only=True):
    pairs: Annotated[list[_Pair], msgspec.Meta(max_length=MAX_ITEMS)]


class _WireReply(_Message, kw_only=True):
    query_id: Any
    answerer: Any


class WireRatingReply(_WireReply, tag="rating.reply", kw_only=True):
    ratings: Annotated[list[int | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireComparisonReply(_WireReply, tag="comparison.reply", kw_only=True):
    preferences: Annotated[list[Preference | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDemonstrationReply(_WireReply, tag="demonstration.reply", kw_only=True):
    demonstrations: Annotated[list[WireSegment | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireCorrectionReply(_WireReply, tag="correction.reply", kw_only=True):
    corrections: Annotated[list[WireCorrection | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDescriptionReply(_WireReply, tag="description.reply", kw_only=True):
    descriptions: Annotated[list[WireDescription | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireDescriptivePreferenceReply(_WireReply, tag="descriptive_preference.reply", kw_only=True):
    preferences: Annotated[list[WireDescriptivePreference | None], msgspec.Meta(max_length=MAX_ITEMS)]


class WireError(_Message, tag="error", kw_only=True):
    query_id: str
    answerer: str
    code: ErrorCode
    message: str


_WireQueries = (
    WireRatingQuery
    | WireComparisonQuery
    | WireDemonstrationQuery
    | WireCorrectionQuery
    | WireDescriptionQuery
    | WireDescriptivePreferenceQuery
)
_WireReplies = (
    WireRatingReply
    | WireComparisonReply
    | WireDemonstrationReply
    | WireCorrectionReply
    | WireDescriptionReply
    | WireDescriptivePreferenceReply
)


class WireRecord(_Message, tag="feedback.record", kw_only=True):
    env_id: str
    query: _WireQueries
    reply: _WireReplies
    answered_at: float
    latency_s: float


# --- wire structs to messages (the constructors validate) ---------------------------------------


def _array(wire: WireArray) -> np.ndarray:
    # frombuffer refuses a byte count that is not a whole number of elements, reshape one that
    # does not fit the shape: either raises, and the checking decoder then says which it was.
    return np.frombuffer(wire.data, WIRE_DTYPES[wire.dtype]).reshape(wire.shape)


def _optional_array(wire: WireArray | msgspec.UnsetType) -> np.ndarray | None:
    return None if wire is UNSET else _array(wire)  # type: ignore[arg-type]


def _sim_state(wire: WireSimState) -> SimState:
    return SimState(
        backend=wire.backend,
        elapsed_steps=wire.elapsed_steps,
        physics=_optional_array(wire.physics),
        prev_obs=_optional_array(wire.prev_obs),
        path_length=None if wire.path_length is UNSET else wire.path_length,  # type: ignore[arg-type]
        reset_seed=None if wire.reset_seed is UNSET else wire.reset_seed,  # type: ignore[arg-type]
        action_history=_optional_array(wire.action_history),
        task=_optional_array(wire.task),
    )


def _segment(wire: WireSegment) -> Segment:
    return Segment(observations=_array(wire.observations), actions=_array(wire.actions), start=_sim_state(wire.start))


def _pair(wire: _Pair) -> tuple[Segment, Segment]:
    return (_segment(wire[0]), _segment(wire[1]))


def _description(wire: WireDescription) -> Description:
    return Description(
        assignments=_array(wire.assignments),
        cluster_ids=_array(wire.cluster_ids),
        mean_observations=_array(wire.mean_observations),
        mean_actions=_array(wire.mean_actions),
        rewards=_array(wire.rewards),
        sizes=_array(wire.sizes),
    )


def _correction(wire: WireCorrection) -> Correction:
    return Correction(segment=None if wire.segment is None else _segment(wire.segment))


def _descriptive_preference(wire: WireDescriptivePreference) -> DescriptivePreference:
    return DescriptivePreference(
        preference=wire.preference,
        first=_description(wire.first),
        second=_description(wire.second),
        first_cluster=None if wire.first_cluster is UNSET else wire.first_cluster,  # type: ignore[arg-type]
        second_cluster=None if wire.second_cluster is UNSET else wire.second_cluster,  # type: ignore[arg-type]
    )


def _replies(convert: Callable[[Any], Any]) -> Callable[[list[Any]], tuple[Any, ...]]:
    return lambda items: tuple(None if item is None else convert(item) for item in items)


_QUERIES: dict[type, Callable[[Any], Message]] = {
    WireRatingQuery: lambda w: RatingQuery(w.query_id, w.env_id, segments=tuple(map(_segment, w.segments))),
    WireComparisonQuery: lambda w: ComparisonQuery(w.query_id, w.env_id, pairs=tuple(map(_pair, w.pairs))),
    WireDemonstrationQuery: lambda w: DemonstrationQuery(
        w.query_id, w.env_id, starts=tuple(map(_sim_state, w.starts)), horizon=w.horizon
    ),
    WireCorrectionQuery: lambda w: CorrectionQuery(w.query_id, w.env_id, segments=tuple(map(_segment, w.segments))),
    WireDescriptionQuery: lambda w: DescriptionQuery(w.query_id, w.env_id, segments=tuple(map(_segment, w.segments))),
    WireDescriptivePreferenceQuery: lambda w: DescriptivePreferenceQuery(
        w.query_id, w.env_id, pairs=tuple(map(_pair, w.pairs))
    ),
}
"""The message of each query struct."""


def _query(wire: Any) -> Message:
    return _QUERIES[type(wire)](wire)


_segments = _replies(_segment)
_corrections = _replies(_correction)
_descriptions = _replies(_description)
_descriptive_preferences = _replies(_descriptive_preference)


_REPLIES: dict[type, Callable[[Any], Message]] = {
    WireRatingReply: lambda w: RatingReply(w.query_id, w.answerer, ratings=tuple(w.ratings)),
    WireComparisonReply: lambda w: ComparisonReply(w.query_id, w.answerer, preferences=tuple(w.preferences)),
    WireDemonstrationReply: lambda w: DemonstrationReply(
        w.query_id, w.answerer, demonstrations=_segments(w.demonstrations)
    ),
    WireCorrectionReply: lambda w: CorrectionReply(w.query_id, w.answerer, corrections=_corrections(w.corrections)),
    WireDescriptionReply: lambda w: DescriptionReply(
        w.query_id, w.answerer, descriptions=_descriptions(w.descriptions)
    ),
    WireDescriptivePreferenceReply: lambda w: DescriptivePreferenceReply(
        w.query_id, w.answerer, preferences=_descriptive_preferences(w.preferences)
    ),
}
"""The message of each reply struct."""


def _reply(wire: Any) -> Message:
    return _REPLIES[type(wire)](wire)


def _message(wire: Any) -> Message:
    if isinstance(wire, _WireQuery):
        return _query(wire)
    if isinstance(wire, _WireReply):
        return _reply(wire)
    if type(wire) is WireError:
        return ErrorReply(query_id=wire.query_id, answerer=wire.answerer, code=wire.code, message=wire.message)
    assert type(wire) is WireRecord
    if wire.query.schema is not UNSET or wire.reply.schema is not UNSET:
        raise ValueError("a schema field inside a record")
    return FeedbackRecord(
        env_id=wire.env_id,
        query=_query(wire.query),  # type: ignore[arg-type]
        reply=_reply(wire.reply),  # type: ignore[arg-type]
        answered_at=wire.answered_at,
        latency_s=wire.latency_s,
    )


# One decoder for all serving threads: msgspec's Encoder and Decoder methods are thread-safe
# (msgspec pull request #402, merged in May 2023, long before the pinned 0.23).
_DECODER = msgspec.msgpack.Decoder(_WireQueries | _WireReplies | WireError | WireRecord)


def decode_valid(data: bytes) -> Message:
    """Decode a valid message of the kinds above (not ``status``).

    Raises:
        Exception: of any type, for anything else (invalid, another schema version, a status
            message); the caller then runs the checking decoder, which says what is wrong.
    """
    wire = _DECODER.decode(data)
    if type(wire.schema) is not int or wire.schema not in SCHEMA_VERSIONS:
        raise ValueError("no schema field, or another version")
    message = _message(wire)
    check_schema_version(wire.schema, message)
    return message
