"""The codec: messages to plain msgpack bytes and back. No pickle anywhere.

Wire form of every message: a msgpack map ``{"schema": 3, "kind": "<kind>", ...fields}``;
arrays are maps ``{"dtype", "shape", "data"}`` (see ``protocol.arrays``). Decoding checks the size
limit before parsing, the schema version and kind before the fields, and turns every failure into
one ``DecodeError`` whose ``code`` says what class of problem it was.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import msgpack
import msgspec
import numpy as np

from protocol import wire_structs
from protocol.arrays import decode_array, encode_array
from protocol.errors import DecodeError, ErrorCode, ProtocolError
from protocol.kinds import KINDS, Asked, Kind
from protocol.limits import MAX_ARRAY_ELEMENTS, MAX_ITEMS, MAX_MESSAGE_BYTES, MAX_STRING_LENGTH
from protocol.messages import (
    SCHEMA_VERSIONS,
    AnswererStatus,
    Backend,
    Correction,
    Description,
    DescriptivePreference,
    ErrorReply,
    FeedbackRecord,
    FeedbackType,
    Message,
    Preference,
    Query,
    Reply,
    Segment,
    SimState,
    check_schema_version,
    schema_version_of,
)

# --- parts -------------------------------------------------------------------------------------


def _sim_state_to_wire(state: SimState) -> dict[str, Any]:
    wire: dict[str, Any] = {"backend": state.backend.value, "elapsed_steps": state.elapsed_steps}
    for name in ("physics", "prev_obs", "action_history", "task"):
        value = getattr(state, name)
        if value is not None:
            wire[name] = encode_array(value)
    for name in ("path_length", "reset_seed"):
        value = getattr(state, name)
        if value is not None:
            wire[name] = value
    return wire


def _sim_state_from_wire(wire: Any) -> SimState:
    fields = _map(
        "start",
        wire,
        required={"backend", "elapsed_steps"},
        optional={"physics", "prev_obs", "action_history", "task", "path_length", "reset_seed"},
    )
    arrays = {
        k: decode_array(f"start.{k}", fields[k])
        for k in ("physics", "prev_obs", "action_history", "task")
        if k in fields
    }
    return SimState(
        backend=_enum("start.backend", Backend, fields["backend"]),
        elapsed_steps=fields["elapsed_steps"],
        path_length=fields.get("path_length"),
        reset_seed=fields.get("reset_seed"),
        **arrays,
    )


def _segment_to_wire(segment: Segment) -> dict[str, Any]:
    return {
        "observations": encode_array(segment.observations),
        "actions": encode_array(segment.actions),
        "start": _sim_state_to_wire(segment.start),
    }


def _segment_from_wire(wire: Any) -> Segment:
    fields = _map("segment", wire, required={"observations", "actions", "start"})
    return Segment(
        observations=decode_array("segment.observations", fields["observations"]),
        actions=decode_array("segment.actions", fields["actions"]),
        start=_sim_state_from_wire(fields["start"]),
    )


def _pair_from_wire(wire: Any) -> tuple[Segment, Segment]:
    if not isinstance(wire, list) or len(wire) != 2:
        raise DecodeError("pairs: each pair must be a list of two segments")
    return (_segment_from_wire(wire[0]), _segment_from_wire(wire[1]))


_DESCRIPTION_COLUMNS = ("assignments", "cluster_ids", "mean_observations", "mean_actions", "rewards", "sizes")


def _description_to_wire(description: Description) -> dict[str, Any]:
    return {name: encode_array(getattr(description, name)) for name in _DESCRIPTION_COLUMNS}


def _description_from_wire(wire: Any) -> Description:
    fields = _map("description", wire, required=set(_DESCRIPTION_COLUMNS))
    return Description(**{name: decode_array(f"description.{name}", fields[name]) for name in _DESCRIPTION_COLUMNS})


def _correction_to_wire(correction: Correction) -> dict[str, Any]:
    return {"segment": None if correction.segment is None else _segment_to_wire(correction.segment)}


def _correction_from_wire(wire: Any) -> Correction:
    fields = _map("correction", wire, required={"segment"})
    return Correction(segment=None if fields["segment"] is None else _segment_from_wire(fields["segment"]))


_JUDGED_CLUSTERS = ("first_cluster", "second_cluster")
"""Optional fields of a descriptive preference (version 4): absent when the regions were judged."""


def _descriptive_preference_to_wire(item: DescriptivePreference) -> dict[str, Any]:
    wire: dict[str, Any] = {
        "preference": item.preference.value,
        "first": _description_to_wire(item.first),
        "second": _description_to_wire(item.second),
    }
    if item.sampled:  # left out otherwise: a region preference keeps its version-3 bytes
        wire.update(first_cluster=item.first_cluster, second_cluster=item.second_cluster)
    return wire


def _descriptive_preference_from_wire(wire: Any) -> DescriptivePreference:
    fields = _map("preference", wire, required={"preference", "first", "second"}, optional=set(_JUDGED_CLUSTERS))
    clusters = {name: fields[name] for name in _JUDGED_CLUSTERS if name in fields}
    if any(value is None for value in clusters.values()):
        raise DecodeError("preference: first_cluster and second_cluster are integers, never nil (absent: the regions)")
    return DescriptivePreference(
        preference=_enum("preference", Preference, fields["preference"]),
        first=_description_from_wire(fields["first"]),
        second=_description_from_wire(fields["second"]),
        **clusters,
    )


# --- whole messages ----------------------------------------------------------------------------

_Encoder = Callable[[Any], dict[str, Any]]
_Decoder = Callable[[dict[str, Any]], Any]


def _query_codec(
    cls: type,
    items_field: str,
    encode_item: Callable[[Any], Any],
    decode_item: Callable[[Any], Any],
    extra: tuple[str, ...] = (),
) -> tuple[_Encoder, _Decoder, set[str]]:
    def encode(message: Any) -> dict[str, Any]:
        wire = {
            "query_id": message.query_id,
            "env_id": message.env_id,
            items_field: [encode_item(item) for item in getattr(message, items_field)],
        }
        wire.update({name: getattr(message, name) for name in extra})
        return wire

    def decode(fields: dict[str, Any]) -> Any:
        items = tuple(decode_item(item) for item in _list(items_field, fields[items_field]))
        return cls(
            query_id=fields["query_id"],
            env_id=fields["env_id"],
            **{items_field: items},
            **{name: fields[name] for name in extra},
        )

    return encode, decode, {"query_id", "env_id", items_field, *extra}


def _reply_codec(
    cls: type, items_field: str, encode_item: Callable[[Any], Any], decode_item: Callable[[Any], Any]
) -> tuple[_Encoder, _Decoder, set[str]]:
    def encode(message: Any) -> dict[str, Any]:
        items = [None if item is None else encode_item(item) for item in getattr(message, items_field)]
        return {"query_id": message.query_id, "answerer": message.answerer, items_field: items}

    def decode(fields: dict[str, Any]) -> Any:
        items = tuple(None if item is None else decode_item(item) for item in _list(items_field, fields[items_field]))
        return cls(query_id=fields["query_id"], answerer=fields["answerer"], **{items_field: items})

    return encode, decode, {"query_id", "answerer", items_field}


def _segment_pair_to_wire(pair: tuple[Segment, Segment]) -> list[dict[str, Any]]:
    return [_segment_to_wire(pair[0]), _segment_to_wire(pair[1])]


def _identity(value: Any) -> Any:
    return value


_ANSWERED_CODECS: dict[FeedbackType, tuple[Callable[[Any], Any], Callable[[Any], Any]]] = {
    FeedbackType.RATING: (_identity, _identity),
    FeedbackType.COMPARISON: (lambda p: p.value, lambda v: _enum("preference", Preference, v)),
    FeedbackType.DEMONSTRATION: (_segment_to_wire, _segment_from_wire),
    FeedbackType.CORRECTION: (_correction_to_wire, _correction_from_wire),
    FeedbackType.DESCRIPTION: (_description_to_wire, _description_from_wire),
    FeedbackType.DESCRIPTIVE_PREFERENCE: (_descriptive_preference_to_wire, _descriptive_preference_from_wire),
}
"""How one answer of each type travels (None, a skipped item, is handled around it)."""
_ASKED_CODECS: dict[Asked, tuple[Callable[[Any], Any], Callable[[Any], Any]]] = {
    Asked.SEGMENT: (_segment_to_wire, _segment_from_wire),
    Asked.PAIR: (_segment_pair_to_wire, _pair_from_wire),
    Asked.START: (_sim_state_to_wire, _sim_state_from_wire),
}
"""How one asked item travels, by what it is (the kinds table says which each type asks)."""
_QUERY_EXTRA: dict[FeedbackType, tuple[str, ...]] = {FeedbackType.DEMONSTRATION: ("horizon",)}
"""Query fields beside the items (plain msgpack values)."""

MessageCodec = tuple[type, tuple[_Encoder, _Decoder, set[str]]]
"""A message class, its encoder and decoder, and its wire fields."""
ItemCodec = tuple[Callable[[Any], Any], Callable[[Any], Any]]
"""How one item of a message travels: to the wire, and back."""


def build_codecs(kinds: Iterable[Kind], answered: Mapping[Any, ItemCodec]) -> dict[str, MessageCodec]:
    """The query and reply codecs of each kind: queries from what their items are (``Asked``),
    replies from ``answered``, each type's answer codec (``KeyError`` names a type without one)."""
    codecs: dict[str, MessageCodec] = {}
    for kind in kinds:
        extra = _QUERY_EXTRA.get(kind.feedback_type, ())
        codecs[kind.query_kind] = (kind.query, _query_codec(kind.query, kind.asked.value, *_ASKED_CODECS[kind.asked],
                                                            extra=extra))  # fmt: skip
        if kind.feedback_type not in answered:
            raise KeyError(f"no answer codec for {kind.feedback_type}: add one to codec._ANSWERED_CODECS")
        codecs[kind.reply_kind] = (kind.reply, _reply_codec(kind.reply, kind.answered, *answered[kind.feedback_type]))
    return codecs


_CODECS = build_codecs(KINDS.values(), _ANSWERED_CODECS)
_KIND_OF: dict[type, str] = {cls: kind for kind, (cls, _) in _CODECS.items()}

QUERY_KINDS: dict[FeedbackType, str] = {t: kind.query_kind for t, kind in KINDS.items()}
REPLY_KINDS: dict[FeedbackType, str] = {t: kind.reply_kind for t, kind in KINDS.items()}


def _to_wire(message: Message) -> dict[str, Any]:
    if isinstance(message, ErrorReply):
        return {
            "kind": "error",
            "query_id": message.query_id,
            "answerer": message.answerer,
            "code": message.code.value,
            "message": message.message,
        }
    if isinstance(message, FeedbackRecord):
        return {
            "kind": "feedback.record",
            "env_id": message.env_id,
            "query": _to_wire(message.query),
            "reply": _to_wire(message.reply),
            "answered_at": message.answered_at,
            "latency_s": message.latency_s,
        }
    if isinstance(message, AnswererStatus):
        return {
            "kind": "status",
            "answerer": message.answerer,
            "env_id": message.env_id,
            "feedback_types": [t.value for t in message.feedback_types],
            "started_at": message.started_at,
            "details": message.details,
        }
    kind = _KIND_OF.get(type(message))
    if kind is None:
        raise ProtocolError(f"cannot encode {type(message).__name__}: not a protocol message")
    encode = _CODECS[kind][1][0]
    return {"kind": kind, **encode(message)}


def _from_wire(wire: Any) -> Message:
    if not isinstance(wire, dict):
        raise DecodeError("a message must be a msgpack map")
    kind = wire.get("kind")
    if kind == "error":
        fields = _map("error", wire, required={"kind", "query_id", "answerer", "code", "message"})
        return ErrorReply(
            query_id=_str("query_id", fields["query_id"]),
            answerer=_str("answerer", fields["answerer"]),
            code=_enum("code", ErrorCode, fields["code"]),
            message=_str("message", fields["message"]),
        )
    if kind == "feedback.record":
        fields = _map("record", wire, required={"kind", "env_id", "query", "reply", "answered_at", "latency_s"})
        # Check the nested kinds before recursing: a record may hold a query and a reply, nothing else.
        query_kind = fields["query"].get("kind") if isinstance(fields["query"], dict) else None
        reply_kind = fields["reply"].get("kind") if isinstance(fields["reply"], dict) else None
        if query_kind not in QUERY_KINDS.values() or reply_kind not in REPLY_KINDS.values():
            raise DecodeError("record: query and reply must be a query and a reply")
        query, reply = _from_wire(fields["query"]), _from_wire(fields["reply"])
        if not isinstance(query, tuple(QUERY_CLASSES)) or not isinstance(reply, tuple(REPLY_CLASSES)):
            raise DecodeError("record: query and reply must be a query and a reply")
        return FeedbackRecord(
            env_id=_str("env_id", fields["env_id"]),
            query=query,  # type: ignore[arg-type]
            reply=reply,  # type: ignore[arg-type]
            answered_at=float(fields["answered_at"]),
            latency_s=float(fields["latency_s"]),
        )
    if kind == "status":
        fields = _map(
            "status", wire, required={"kind", "answerer", "env_id", "feedback_types", "started_at", "details"}
        )
        if not isinstance(fields["details"], dict):
            raise DecodeError("status.details: expected a map")
        return AnswererStatus(
            answerer=_str("answerer", fields["answerer"]),
            env_id=_str("env_id", fields["env_id"]),
            feedback_types=tuple(
                _enum("feedback_types", FeedbackType, t) for t in _list("feedback_types", fields["feedback_types"])
            ),
            started_at=float(fields["started_at"]),
            details=fields["details"],
        )
    if kind not in _CODECS:
        raise DecodeError(
            f"unknown message kind {kind!r}; known: {sorted([*_CODECS, 'error', 'feedback.record', 'status'])}",
            code=ErrorCode.UNSUPPORTED_TYPE,
        )
    _, (_, decode, field_names) = _CODECS[kind]
    fields = _map(kind, {k: v for k, v in wire.items() if k != "kind"}, required=field_names)
    return decode(fields)  # type: ignore[no-any-return]


QUERY_CLASSES = tuple(_CODECS[kind][0] for kind in QUERY_KINDS.values())
REPLY_CLASSES = tuple(_CODECS[kind][0] for kind in REPLY_KINDS.values())


def _plain(value: Any) -> Any:
    """Numpy scalars (in status details) as the Python values msgpack writes."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} cannot travel")


_SPOKEN = " and ".join(map(str, SCHEMA_VERSIONS))
"""The versions this side reads, as the mismatch error says them."""

_ENCODER = msgspec.msgpack.Encoder(enc_hook=_plain)
"""Writes the same bytes as ``msgpack.packb(..., use_bin_type=True)`` (the golden-bytes tests hold
it to that), in a third of the time; thread-safe, as the decoder in ``wire_structs``."""


def encode(message: Message) -> bytes:
    """Encode a message to msgpack bytes.

    Raises:
        ProtocolError: the message is not a protocol message, or encodes to more than
            ``MAX_MESSAGE_BYTES``.
    """
    try:
        data = _ENCODER.encode({"schema": schema_version_of(message), **_to_wire(message)})
    except TypeError as error:  # only reachable by a message built around its constructor's checks
        raise ProtocolError(f"cannot encode {type(message).__name__}: {error}") from None
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    return data


def peek_query_id(data: bytes) -> str | None:
    """The top-level ``query_id`` of an encoded message, read without decoding anything else.

    For answers given before a message is decoded (e.g. ``overloaded``); None when the bytes are not
    a map with a string ``query_id`` within the size limits.
    """
    if len(data) > MAX_MESSAGE_BYTES:
        return None
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=MAX_MESSAGE_BYTES)
    unpacker.feed(data)
    try:
        for _ in range(min(unpacker.read_map_header(), 64)):
            key = unpacker.unpack()
            if key == "query_id":
                value = unpacker.unpack()
                return value if isinstance(value, str) and 0 < len(value) <= MAX_STRING_LENGTH else None
            unpacker.skip()
    except Exception:  # any malformed input: there is no readable id
        return None
    return None


def decode(data: bytes) -> Message:
    """Decode msgpack bytes into a message, validating everything.

    Raises:
        DecodeError: with ``code`` ``bad_request`` (malformed, oversized, invalid fields),
            ``schema_version_mismatch`` or ``unsupported_type`` (unknown kind). Its ``query_id``
            is the query id if it could be read, else None.
    """
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    if wire_structs.USABLE:
        # Valid messages decode in C; anything it refuses is decoded again below, by the checks
        # that say what is wrong (they, not this path, define what is valid).
        with contextlib.suppress(Exception):
            return wire_structs.decode_valid(data)
    return _checked_decode(data)


def _checked_decode(data: bytes) -> Message:
    """``decode`` without the fast path: every check in Python, each failure named."""
    try:
        wire = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=MAX_MESSAGE_BYTES,
            max_array_len=MAX_ARRAY_ELEMENTS,
            max_map_len=MAX_ITEMS * 4,
            max_ext_len=0,
        )
    except Exception as error:  # msgpack raises many types (ValueError, ExtraData, FormatError...)
        raise DecodeError(f"not valid msgpack: {error or type(error).__name__}") from None
    query_id = wire.get("query_id") if isinstance(wire, dict) else None
    query_id = query_id if isinstance(query_id, str) and 0 < len(query_id) <= MAX_STRING_LENGTH else None
    try:
        if not isinstance(wire, dict):
            raise DecodeError("a message must be a msgpack map")
        schema = wire.pop("schema", None)
        if type(schema) is not int or schema not in SCHEMA_VERSIONS:
            raise DecodeError(
                f"schema version {schema!r} is not supported; this side speaks {_SPOKEN}",
                code=ErrorCode.SCHEMA_VERSION_MISMATCH,
            )
        message = _from_wire(wire)
        check_schema_version(schema, message)
        return message
    except ProtocolError as error:
        raise DecodeError(error.message, code=error.code, query_id=query_id) from None
    except (TypeError, ValueError, KeyError, AttributeError) as error:
        raise DecodeError(f"invalid message: {error}", query_id=query_id) from None


# --- validation helpers ------------------------------------------------------------------------


def _map(name: str, wire: Any, *, required: set[str], optional: set[str] = frozenset()) -> dict[str, Any]:  # type: ignore[assignment]
    if not isinstance(wire, dict):
        raise DecodeError(f"{name}: expected a map")
    if wire.keys() == required:  # the common case, in one comparison
        return wire
    keys = set(wire)
    if missing := required - keys:
        raise DecodeError(f"{name}: missing field(s) {sorted(missing)}")
    if unknown := keys - required - optional:
        raise DecodeError(f"{name}: unknown field(s) {sorted(map(str, unknown))}")
    return wire


def _list(name: str, wire: Any) -> list[Any]:
    if not isinstance(wire, list):
        raise DecodeError(f"{name}: expected a list")
    if len(wire) > MAX_ITEMS:
        raise DecodeError(f"{name}: {len(wire)} items exceed the limit of {MAX_ITEMS}")
    return wire


def _str(name: str, wire: Any) -> str:
    if not isinstance(wire, str):
        raise DecodeError(f"{name}: expected a string")
    return wire


def _enum(name: str, enum: Any, wire: Any) -> Any:
    try:
        return enum(wire)
    except ValueError:
        raise DecodeError(f"{name}: {wire!r} is not one of {[e.value for e in enum]}") from None


__all__ = ["QUERY_CLASSES", "QUERY_KINDS", "REPLY_CLASSES", "REPLY_KINDS", "Query", "Reply", "decode", "encode"]
