"""Malformed and unanswerable queries, and the error reply each must get from any answerer.

Shared by the oracle's bad-input tests and the conformance suite that runs against every answerer.
Bytes the codec would refuse to encode are built with msgpack directly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

import protocol as p
from oracle_server.ask import one_query_per_type
from protocol import ErrorCode, FeedbackType
from protocol.limits import MAX_ARRAY_ELEMENTS, MAX_ITEMS
from simulation.simulators import make_simulator
from tests.support import TEST_ENV
from tests.support.messages import pack, to_wire, wire_array

QUERY_ID = "bad-1"
"""The id of every tampered query that still has a readable, valid one."""


def _physics_size() -> int:
    sim = make_simulator(TEST_ENV)
    try:
        return sim.state_size
    finally:
        sim.close()


PHYSICS_SIZE = _physics_size()
"""Length of ``SimState.physics`` that the oracle's simulator of ``TEST_ENV`` takes."""


def base_query(segments: list[p.Segment]) -> p.RatingQuery:
    return p.RatingQuery(QUERY_ID, TEST_ENV, segments=(segments[0], segments[1]))


def tampered(edit: Callable[[dict[str, Any], list[p.Segment]], object], query: str = "rating") -> Callable[..., bytes]:
    """A payload builder: the wire map of a valid query of type ``query``, changed by ``edit``."""

    def build(segments: list[p.Segment]) -> bytes:
        if query == "rating":
            message: p.Message = base_query(segments)
        else:
            message = {q.feedback_type.value: q for q in one_query_per_type(TEST_ENV, segments, "x")}[query]
        wire = to_wire(message)
        wire["query_id"] = QUERY_ID
        edit(wire, segments)
        return pack(wire)

    return build


def raw(data: bytes) -> Callable[[list[p.Segment]], bytes]:
    return lambda segments: data


def _set(path: tuple[Any, ...], value: Any) -> Callable[[dict[str, Any], list[p.Segment]], None]:
    """An edit that sets ``wire[path[0]][path[1]]... = value`` (a callable value gets the segments)."""

    def edit(wire: dict[str, Any], segments: list[p.Segment]) -> None:
        target: Any = wire
        for step in path[:-1]:
            target = target[step]
        target[path[-1]] = value(segments) if callable(value) else value

    return edit


def _delete(path: tuple[Any, ...]) -> Callable[[dict[str, Any], list[p.Segment]], None]:
    def edit(wire: dict[str, Any], segments: list[p.Segment]) -> None:
        target: Any = wire
        for step in path[:-1]:
            target = target[step]
        del target[path[-1]]

    return edit


def _observations_with(index: tuple[int, int], value: float, segment: int = 0) -> Callable[[list[p.Segment]], Any]:
    def make(segments: list[p.Segment]) -> Any:
        observations = np.array(segments[segment].observations)
        observations[index] = value
        return wire_array(observations)

    return make


@dataclass(frozen=True)
class Bad:
    """A bad payload and the error reply it must get.

    Attributes:
        name: test id.
        build: makes the payload from the session's segments.
        code: the error code of the reply.
        words: all appear in the reply's message (it names the problem).
        query_id: the reply's ``query_id`` (``unknown`` where the payload has no valid one).
        key: the feedback type whose query key the payload goes to.
    """

    name: str
    build: Callable[[list[p.Segment]], bytes]
    code: ErrorCode
    words: tuple[str, ...]
    query_id: str = QUERY_ID
    key: FeedbackType = FeedbackType.RATING


BAD_REQUEST, UNSUPPORTED = ErrorCode.BAD_REQUEST, ErrorCode.UNSUPPORTED_TYPE
NO_REPLAY = ErrorCode.SEGMENT_DOES_NOT_REPLAY
SEGMENT0 = ("segments", 0)
NO_ACTIONS = np.zeros(0, dtype=np.int64)

CASES = [
    # --- not a message at all
    *[
        Bad(f"random-bytes-{n}", raw(np.random.default_rng(n).bytes(n)), BAD_REQUEST, ("msgpack",), "unknown")
        for n in (1, 3, 16, 255, 4096, 100_000)
    ],
    Bad("empty-payload", raw(b""), BAD_REQUEST, ("msgpack",), "unknown"),
    Bad("a-list-not-a-map", raw(pack([1, 2, 3])), BAD_REQUEST, ("map",), "unknown"),
    Bad("reserved-byte-0xc1", raw(b"\xc1"), BAD_REQUEST, ("msgpack",), "unknown"),
    Bad(
        "trailing-bytes",
        lambda segments: p.encode(base_query(segments)) + b"\x00",
        BAD_REQUEST,
        ("msgpack", "extra data"),
        "unknown",
    ),
    Bad("non-str-map-key", raw(pack({1: 2})), BAD_REQUEST, ("msgpack",), "unknown"),
    Bad("ext-type", raw(pack({"schema": msgpack.ExtType(5, b"x")})), BAD_REQUEST, ("msgpack",), "unknown"),
    # --- envelope: schema first, then kind
    Bad("schema-2", tampered(_set(("schema",), 2)), ErrorCode.SCHEMA_VERSION_MISMATCH, ("2", "speaks 3 and 4")),
    Bad("schema-5", tampered(_set(("schema",), 5)), ErrorCode.SCHEMA_VERSION_MISMATCH, ("5", "speaks 3 and 4")),
    Bad("schema-missing", tampered(_delete(("schema",))), ErrorCode.SCHEMA_VERSION_MISMATCH, ("speaks 3 and 4",)),
    Bad("schema-as-str", tampered(_set(("schema",), "3")), ErrorCode.SCHEMA_VERSION_MISMATCH, ("'3'", "speaks 3")),
    Bad(
        "schema-5-and-unknown-kind",
        tampered(lambda w, s: w.update(schema=5, kind="rating.query.v2")),
        ErrorCode.SCHEMA_VERSION_MISMATCH,
        ("speaks 3 and 4",),
    ),
    Bad("unknown-kind", tampered(_set(("kind",), "rating.querry")), UNSUPPORTED, ("'rating.querry'",)),
    Bad("kind-missing", tampered(_delete(("kind",))), UNSUPPORTED, ("kind",)),
    Bad(
        "comparison-to-the-rating-key",
        tampered(lambda w, s: None, query="comparison"),
        UNSUPPORTED,
        ("rating", "ComparisonQuery"),
    ),
    Bad(
        "rating-to-the-description-key",
        tampered(lambda w, s: None),
        UNSUPPORTED,
        ("description", "RatingQuery"),
        key=FeedbackType.DESCRIPTION,
    ),
    Bad(
        "a-reply-to-the-rating-key",
        raw(p.encode(p.RatingReply(QUERY_ID, "someone", ratings=(3,)))),
        UNSUPPORTED,
        ("RatingReply",),
    ),
    # --- fields
    Bad("extra-top-level-field", tampered(_set(("rewards",), [1.0])), BAD_REQUEST, ("unknown field", "rewards")),
    Bad("extra-segment-field", tampered(_set((*SEGMENT0, "rewards"), [1.0])), BAD_REQUEST, ("segment", "rewards")),
    Bad(
        "extra-start-field",
        tampered(_set((*SEGMENT0, "start", "qpos"), [1.0])),
        BAD_REQUEST,
        ("start", "unknown field", "qpos"),
    ),
    Bad(
        "extra-array-field",
        tampered(_set((*SEGMENT0, "observations", "order"), "C")),
        BAD_REQUEST,
        ("segment.observations", "dtype, shape and data"),
    ),
    Bad("missing-segments", tampered(_delete(("segments",))), BAD_REQUEST, ("missing", "segments")),
    Bad("missing-start", tampered(_delete((*SEGMENT0, "start"))), BAD_REQUEST, ("segment", "missing", "start")),
    Bad("segments-not-a-list", tampered(_set(("segments",), "all")), BAD_REQUEST, ("segments", "list")),
    Bad("no-segments", tampered(_set(("segments",), [])), BAD_REQUEST, ("segments", "1-256")),
    Bad(
        "too-many-segments",
        tampered(lambda w, s: w.update(segments=w["segments"][:1] * (MAX_ITEMS + 1))),
        BAD_REQUEST,
        ("segments", f"{MAX_ITEMS + 1} items exceed"),
    ),
    Bad("query-id-with-slash", tampered(_set(("query_id",), "a/b")), BAD_REQUEST, ("query_id",), "unknown"),
    Bad("query-id-wildcard", tampered(_set(("query_id",), "q*")), BAD_REQUEST, ("query_id",), "unknown"),
    Bad("query-id-int", tampered(_set(("query_id",), 7)), BAD_REQUEST, ("query_id",), "unknown"),
    Bad("env-id-with-space", tampered(_set(("env_id",), "Hopper v5")), BAD_REQUEST, ("env_id",)),
    Bad("elapsed-steps-bool", tampered(_set((*SEGMENT0, "start", "elapsed_steps"), True)), BAD_REQUEST, ("elapsed",)),
    Bad("elapsed-steps-negative", tampered(_set((*SEGMENT0, "start", "elapsed_steps"), -1)), BAD_REQUEST, ("elapsed",)),
    Bad("unknown-backend", tampered(_set((*SEGMENT0, "start", "backend"), "bullet")), BAD_REQUEST, ("'bullet'",)),
    # --- shapes and dtypes
    Bad(
        "fewer-actions-than-observations",
        tampered(_set((*SEGMENT0, "actions"), lambda s: wire_array(s[0].actions[:-1]))),
        BAD_REQUEST,
        ("observations", "actions"),
    ),
    Bad(
        "bytes-do-not-fit-the-shape",
        tampered(_set((*SEGMENT0, "observations", "data"), b"\x00" * 36)),
        BAD_REQUEST,
        ("segment.observations", "36 bytes do not fit shape"),
    ),
    Bad(
        "one-dimensional-observations",
        tampered(_set((*SEGMENT0, "observations"), lambda s: wire_array(s[0].observations[:, 0].copy()))),
        BAD_REQUEST,
        ("segment.observations", "shape"),
    ),
    Bad(
        "big-endian-observations",
        tampered(_set((*SEGMENT0, "observations", "dtype"), ">f8")),
        BAD_REQUEST,
        ("segment.observations", "'>f8'"),
    ),
    Bad(
        "integer-physics",
        tampered(_set((*SEGMENT0, "start", "physics"), wire_array(np.zeros(PHYSICS_SIZE, dtype=np.int64)))),
        BAD_REQUEST,
        ("start.physics", "dtype"),
    ),
    Bad(
        "five-dimensional-observations",
        tampered(_set((*SEGMENT0, "observations"), {"dtype": "<f8", "shape": [1, 1, 1, 1, 11], "data": bytes(88)})),
        BAD_REQUEST,
        ("segment.observations", "at most 4"),
    ),
    Bad(
        "declared-elements-over-the-limit",
        tampered(
            _set(
                (*SEGMENT0, "observations"),
                {"dtype": "<f4", "shape": [MAX_ARRAY_ELEMENTS + 1, 1], "data": bytes(16)},
            )
        ),
        BAD_REQUEST,
        ("segment.observations", f"{MAX_ARRAY_ELEMENTS + 1} elements exceed the limit"),
    ),
    Bad(
        "declared-elements-overflow-int64",
        tampered(_set((*SEGMENT0, "observations"), {"dtype": "<f8", "shape": [2**32, 2**32, 2**32], "data": b""})),
        BAD_REQUEST,
        ("segment.observations", "elements exceed the limit"),
    ),
    # --- numbers
    Bad(
        "nan-observation",
        tampered(_set((*SEGMENT0, "observations"), _observations_with((2, 3), np.nan))),
        BAD_REQUEST,
        ("segment.observations", "NaN"),
    ),
    Bad(
        "inf-observation",
        tampered(_set((*SEGMENT0, "observations"), _observations_with((0, 0), np.inf))),
        BAD_REQUEST,
        ("segment.observations", "infinite"),
    ),
    Bad(
        "minus-inf-action",
        tampered(_set((*SEGMENT0, "actions"), lambda s: wire_array(np.where(np.eye(len(s[0]), 3) > 0, -np.inf, 0.0)))),
        BAD_REQUEST,
        ("segment.actions", "infinite"),
    ),
    Bad(
        "nan-physics",
        tampered(_set((*SEGMENT0, "start", "physics"), wire_array(np.full(PHYSICS_SIZE, np.nan)))),
        BAD_REQUEST,
        ("start.physics", "NaN"),
    ),
    # --- valid messages this answerer cannot answer
    Bad(
        "wrong-environment",
        tampered(_set(("env_id",), "Walker2d-v5")),
        ErrorCode.WRONG_ENVIRONMENT,
        ("Walker2d-v5", TEST_ENV),
    ),
    Bad(
        "observations-do-not-replay",
        tampered(_set(("segments", 1, "observations"), _observations_with((3, 1), 0.5, segment=1))),
        NO_REPLAY,
        ("item 1", "observation 3"),
    ),
    Bad(
        "physics-of-the-wrong-size",
        tampered(_set((*SEGMENT0, "start", "physics"), lambda s: wire_array(s[0].start.physics[:-3].copy()))),
        NO_REPLAY,
        ("item 0", "start.physics", f"{PHYSICS_SIZE - 3} values", f"needs {PHYSICS_SIZE}"),
    ),
    Bad(
        "start-past-the-time-limit",
        tampered(_set(("segments", 1, "start", "elapsed_steps"), 1000)),
        NO_REPLAY,
        ("item 1", "elapsed_steps"),
    ),
    Bad(
        "actions-of-the-wrong-width",
        tampered(_set((*SEGMENT0, "actions"), lambda s: wire_array(np.zeros((len(s[0]), 5), dtype=np.float32)))),
        NO_REPLAY,
        ("item 0", "actions"),
    ),
    Bad(
        "observations-of-the-wrong-width",
        tampered(_set((*SEGMENT0, "observations"), lambda s: wire_array(s[0].observations[:, :5].copy()))),
        NO_REPLAY,
        ("item 0", "(5,)", "(11,)"),
    ),
    Bad(
        "highway-start-in-mujoco",
        tampered(
            _set(
                (*SEGMENT0, "start"),
                {"backend": "highway", "elapsed_steps": 0, "reset_seed": 1, "action_history": wire_array(NO_ACTIONS)},
            )
        ),
        NO_REPLAY,
        ("item 0", "highway"),
    ),
    # --- other types
    Bad(
        "correction-does-not-replay",
        tampered(_set(("segments", 0, "observations"), _observations_with((1, 0), 9.0)), query="correction"),
        NO_REPLAY,
        ("item 0", "observation 1"),
        key=FeedbackType.CORRECTION,
    ),
    Bad(
        "description-does-not-replay",
        tampered(_set(("segments", 0, "observations"), _observations_with((4, 2), -3.0)), query="description"),
        NO_REPLAY,
        ("item 0", "observation 4"),
        key=FeedbackType.DESCRIPTION,
    ),
    Bad(
        "comparison-second-segment-does-not-replay",
        tampered(_set(("pairs", 0, 1, "observations"), _observations_with((2, 0), 5.0, segment=1)), query="comparison"),
        NO_REPLAY,
        ("item 0", "second segment", "observation 2"),
        key=FeedbackType.COMPARISON,
    ),
    Bad(
        "descriptive-preference-first-segment-does-not-replay",
        tampered(
            _set(("pairs", 0, 0, "observations"), _observations_with((0, 4), 5.0)), query="descriptive_preference"
        ),
        NO_REPLAY,
        ("item 0", "first segment", "observation 0"),
        key=FeedbackType.DESCRIPTIVE_PREFERENCE,
    ),
    Bad(
        "demonstration-horizon-0",
        tampered(_set(("horizon",), 0), query="demonstration"),
        BAD_REQUEST,
        ("horizon",),
        key=FeedbackType.DEMONSTRATION,
    ),
    Bad(
        "demonstration-horizon-missing",
        tampered(_delete(("horizon",)), query="demonstration"),
        BAD_REQUEST,
        ("missing", "horizon"),
        key=FeedbackType.DEMONSTRATION,
    ),
    Bad(
        "demonstration-from-a-wrong-size-state",
        tampered(_set(("starts", 0, "physics"), wire_array(np.zeros(3))), query="demonstration"),
        NO_REPLAY,
        ("item 0", f"needs {PHYSICS_SIZE}"),
        key=FeedbackType.DEMONSTRATION,
    ),
    Bad(
        "comparison-pair-of-three",
        tampered(lambda w, s: w["pairs"][0].append(w["pairs"][0][0]), query="comparison"),
        BAD_REQUEST,
        ("pairs", "two segments"),
        key=FeedbackType.COMPARISON,
    ),
]
