"""The codec: round trips of every message class, the exact wire form, and rejection of bad bytes."""

from __future__ import annotations

import pickle
import random
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

import protocol as p
from protocol.limits import MAX_ARRAY_DIMS, MAX_ARRAY_ELEMENTS, MAX_ITEMS, MAX_MESSAGE_BYTES, MAX_SEGMENT_STEPS
from tests.support.messages import MESSAGES, Make, assert_same, expect_decode_error, pack, to_wire

BAD = p.ErrorCode.BAD_REQUEST
DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

# --- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "build"), MESSAGES, ids=[name for name, _ in MESSAGES])
def test_round_trip_preserves_everything(name: str, build: Any) -> None:
    message = build()
    data = p.encode(message)
    decoded = p.decode(data)
    assert_same(message, decoded)
    assert p.encode(decoded) == data, "re-encoding a decoded message must give the same bytes"


def test_every_message_class_is_covered() -> None:
    classes = {type(build()) for _, build in MESSAGES}
    expected = {
        *p.QUERY_TYPES.values(),
        p.RatingReply,
        p.ComparisonReply,
        p.DemonstrationReply,
        p.CorrectionReply,
        p.DescriptionReply,
        p.DescriptivePreferenceReply,
        p.ErrorReply,
        p.FeedbackRecord,
        p.AnswererStatus,
    }
    assert classes == expected


@pytest.mark.parametrize(("name", "build"), MESSAGES, ids=[name for name, _ in MESSAGES])
def test_envelope_schema_and_kind(name: str, build: Any) -> None:
    message = build()
    wire = to_wire(message)
    assert wire["schema"] == p.schema_version_of(message) == (4 if name.endswith("sampled-clusters") else 3)
    assert type(wire["schema"]) is int
    assert wire["kind"] == name.split("/")[0]
    if isinstance(message, p.Query):  # type: ignore[arg-type]
        assert wire["kind"] == p.QUERY_KINDS[message.feedback_type]
    if isinstance(message, p.FeedbackRecord):
        assert "schema" not in wire["query"] and "schema" not in wire["reply"], "nested messages carry no schema"
        assert wire["query"]["kind"].endswith(".query") and wire["reply"]["kind"].endswith(".reply")


def test_kinds_follow_feedback_type_values() -> None:
    for feedback_type in p.FeedbackType:
        assert p.QUERY_KINDS[feedback_type] == f"{feedback_type.value}.query"
        assert p.REPLY_KINDS[feedback_type] == f"{feedback_type.value}.reply"
        assert p.QUERY_TYPES[feedback_type].feedback_type is feedback_type


@pytest.mark.parametrize("obs_dtype", [np.float32, np.float64])
@pytest.mark.parametrize("act", ["f4", "f8", "i4", "i8"])
def test_arrays_keep_dtype_shape_and_bits(obs_dtype: Any, act: str) -> None:
    special = np.array(
        [
            0.0,
            -0.0,
            1e-45 if obs_dtype is np.float32 else 5e-324,
            np.finfo(obs_dtype).max,
            -np.finfo(obs_dtype).max,
            np.finfo(obs_dtype).tiny,
            1 / 3,
            -2.5,
        ],
        dtype=obs_dtype,
    )
    observations = np.resize(special, (4, 5, 5)).astype(obs_dtype)
    actions = (
        np.array([[0.1, -0.0], [1 / 3, 1e-30], [-1.0, 2.0], [0.5, 0.25]], dtype=act)
        if act[0] == "f"
        else np.array([0, 4, np.iinfo(act).max, np.iinfo(act).min], dtype=act)
    )
    segment = p.Segment(observations, actions, Make.highway_state() if act[0] == "i" else Make.mujoco_state())
    decoded = p.decode(p.encode(p.RatingQuery("q", "e", (segment,))))
    assert isinstance(decoded, p.RatingQuery)
    out = decoded.segments[0]
    assert out.observations.dtype == np.dtype(obs_dtype) and out.observations.shape == (4, 5, 5)
    assert out.observations.tobytes() == observations.tobytes()
    assert np.signbit(out.observations).tolist() == np.signbit(observations).tolist()
    assert out.actions.dtype == np.dtype(act) and out.actions.tobytes() == actions.tobytes()


def test_big_endian_arrays_travel_as_little_endian() -> None:
    observations = np.arange(6, dtype=">f8").reshape(3, 2) / 3
    segment = p.Segment(observations, np.arange(3, dtype=">i8"), Make.highway_state())
    wire = to_wire(p.RatingQuery("q", "e", (segment,)))["segments"][0]
    assert wire["observations"]["dtype"] == "<f8" and wire["actions"]["dtype"] == "<i8"
    assert wire["observations"]["data"] == observations.astype("<f8").tobytes()
    out = p.decode(p.encode(p.RatingQuery("q", "e", (segment,)))).segments[0]  # type: ignore[union-attr]
    assert np.array_equal(out.observations, observations) and out.observations.dtype == np.float64


def test_array_wire_form_is_dtype_shape_and_raw_little_endian_c_order() -> None:
    observations = np.asfortranarray(np.arange(12, dtype=np.float32).reshape(2, 3, 2))
    segment = p.Segment(observations, np.zeros((2, 1), np.float32), Make.mujoco_state())
    array = to_wire(p.RatingQuery("q", "e", (segment,)))["segments"][0]["observations"]
    assert array == {"dtype": "<f4", "shape": [2, 3, 2], "data": np.arange(12, dtype="<f4").tobytes()}
    assert isinstance(array["data"], bytes)


def test_decoded_arrays_are_read_only() -> None:
    decoded = p.decode(p.encode(Make.rating_query()))
    segment = decoded.segments[0]  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="read-only"):
        segment.observations[0, 0] = 1.0


def test_correction_found_and_not_found_are_distinct_from_skipped() -> None:
    reply = p.CorrectionReply("q", "a", (p.Correction(Make.segment()), p.Correction(None), None))
    wire = to_wire(reply)["corrections"]
    assert wire[1] == {"segment": None} and wire[2] is None and set(wire[0]) == {"segment"}
    decoded = p.decode(p.encode(reply))
    assert [c is not None and c.found for c in decoded.corrections] == [True, False, False]  # type: ignore[union-attr]
    assert decoded.corrections[2] is None  # type: ignore[union-attr]


def test_encode_rejects_non_messages_and_oversized_messages() -> None:
    with pytest.raises(p.ProtocolError, match="not a protocol message"):
        p.encode(Make.segment())  # type: ignore[arg-type]
    big = p.Segment(np.zeros((MAX_SEGMENT_STEPS, 2100)), np.zeros((MAX_SEGMENT_STEPS, 1)), Make.mujoco_state())
    with pytest.raises(p.ProtocolError, match="exceeds the limit"):
        p.encode(p.RatingQuery("q", "e", (big,)))


# --- the worked example of docs/protocol.md ----------------------------------------------------

EXAMPLE_QUERY_HEX = (
    "85a6736368656d6103a46b696e64ac726174696e672e7175657279a871756572795f6964a3712d31a6656e765f6964a6546f792d7630"
    "a87365676d656e74739183ac6f62736572766174696f6e7383a56474797065a33c6634a57368617065920202a464617461c410000000"
    "000000803f0000003f000080bfa7616374696f6e7383a56474797065a33c6634a57368617065920201a464617461c4080000803e0000"
    "80bea5737461727483a76261636b656e64a66d756a6f636fad656c61707365645f737465707300a77068797369637383a56474797065"
    "a33c6638a573686170659103a464617461c4180000000000000000000000000000e03f0000000000000000"
)
EXAMPLE_REPLY_HEX = (
    "85a6736368656d6103a46b696e64ac726174696e672e7265706c79a871756572795f6964a3712d31a8616e737765726572a26131a772"
    "6174696e67739107"
)
EXAMPLE_ERROR_HEX = (
    "86a6736368656d6103a46b696e64a56572726f72a871756572795f6964a3712d31a8616e737765726572a26131a4636f6465b177726f"
    "6e675f656e7669726f6e6d656e74a76d657373616765bd7468697320616e73776572657220686f6c647320486f707065722d7635"
)


def _example_messages() -> list[tuple[Any, str]]:
    segment = p.Segment(
        observations=np.array([[0.0, 1.0], [0.5, -1.0]], dtype=np.float32),
        actions=np.array([[0.25], [-0.25]], dtype=np.float32),
        start=p.SimState(backend=p.Backend.MUJOCO, elapsed_steps=0, physics=np.array([0.0, 0.5, 0.0])),
    )
    return [
        (p.RatingQuery(query_id="q-1", env_id="Toy-v0", segments=(segment,)), EXAMPLE_QUERY_HEX),
        (p.RatingReply(query_id="q-1", answerer="a1", ratings=(7,)), EXAMPLE_REPLY_HEX),
        (
            p.ErrorReply(
                query_id="q-1",
                answerer="a1",
                code=p.ErrorCode.WRONG_ENVIRONMENT,
                message="this answerer holds Hopper-v5",
            ),
            EXAMPLE_ERROR_HEX,
        ),
    ]


def _hex_dump(data: bytes) -> str:
    return "\n".join(f"{i:04x}  " + data[i : i + 16].hex(" ") for i in range(0, len(data), 16))


@pytest.mark.parametrize("index", [0, 1, 2])
def test_wire_bytes_are_stable(index: int) -> None:
    """Golden bytes: any change here changes the wire format and must bump SCHEMA_VERSION."""
    message, expected = _example_messages()[index]
    data = p.encode(message)
    assert data.hex() == expected
    assert_same(message, p.decode(bytes.fromhex(expected)))


@pytest.mark.parametrize("index", [0, 1, 2])
def test_spec_shows_the_real_bytes(index: int) -> None:
    message, _ = _example_messages()[index]
    assert _hex_dump(p.encode(message)) in DOC.read_text(encoding="utf-8")


# --- bad bytes ---------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(8))
def test_random_bytes_are_rejected(seed: int) -> None:
    rng = random.Random(seed)
    for length in (1, 2, 7, 64, 1000):
        data = bytes(rng.randrange(256) for _ in range(length))
        with pytest.raises(p.DecodeError) as info:
            p.decode(data)
        assert isinstance(info.value.code, p.ErrorCode) and info.value.message


@pytest.mark.parametrize("seed", range(4))
def test_mutated_messages_decode_or_raise_decode_error(seed: int) -> None:
    rng = random.Random(seed)
    originals = [p.encode(build()) for _, build in MESSAGES[::3]]
    rejected = 0
    for _ in range(300):
        data = bytearray(rng.choice(originals))
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        try:
            p.decode(bytes(data))
        except p.DecodeError:
            rejected += 1
    assert rejected > 0


def test_empty_and_non_map_payloads() -> None:
    expect_decode_error(b"", BAD, "not valid msgpack")
    for value in (1, "rating.query", [1, 2], None, b"\x85"):
        expect_decode_error(pack(value), BAD, "map")


def test_every_truncation_is_rejected() -> None:
    data = p.encode(Make.rating_query())
    for cut in range(len(data)):
        expect_decode_error(data[:cut], BAD, "not valid msgpack")


def test_trailing_bytes_are_rejected() -> None:
    expect_decode_error(p.encode(p.RatingReply("q", "a", (1,))) + b"\x00", BAD, "not valid msgpack")


@pytest.mark.parametrize("schema", [0, 1, 2, 5, -1, 99, "3", None, [3]])
def test_wrong_schema_version(schema: Any) -> None:
    wire = to_wire(Make.rating_query())
    if schema is None:
        del wire["schema"]
    else:
        wire["schema"] = schema
    error = expect_decode_error(
        pack(wire), p.ErrorCode.SCHEMA_VERSION_MISMATCH, "schema version", "this side speaks 3 and 4"
    )
    assert error.query_id == "q-1"


def test_schema_is_checked_before_kind_and_fields() -> None:
    """A future version may add kinds and fields: the answer must still be a version mismatch."""
    error = expect_decode_error(
        pack({"schema": 5, "kind": "ranking.query", "query_id": "q-9", "new": 1}), p.ErrorCode.SCHEMA_VERSION_MISMATCH
    )
    assert error.query_id == "q-9"


@pytest.mark.parametrize("schema", [True, 3.0, 4.0])
def test_schema_must_be_the_integer_three_or_four(schema: Any) -> None:
    wire = to_wire(Make.rating_query())
    wire["schema"] = schema
    expect_decode_error(pack(wire), p.ErrorCode.SCHEMA_VERSION_MISMATCH)


def test_a_version_3_message_is_read_as_version_4_too() -> None:
    wire = to_wire(Make.rating_query())
    assert wire["schema"] == 3
    wire["schema"] = 4
    assert_same(Make.rating_query(), p.decode(pack(wire)))


@pytest.mark.parametrize("kind", ["rating.qwery", "ranking.query", "rating", "Rating.Query", "", 7])
def test_unknown_kind(kind: Any) -> None:
    wire = to_wire(Make.rating_query())
    wire["kind"] = kind
    error = expect_decode_error(pack(wire), p.ErrorCode.UNSUPPORTED_TYPE, "unknown message kind", repr(kind))
    assert error.query_id == "q-1"


def test_missing_kind() -> None:
    wire = to_wire(Make.rating_query())
    del wire["kind"]
    expect_decode_error(pack(wire), p.ErrorCode.UNSUPPORTED_TYPE, "unknown message kind None")


def _tamper(message: Any, path: tuple[Any, ...], value: Any = None, *, delete: bool = False) -> bytes:
    wire = to_wire(message)
    node = wire
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return pack(wire)


SEG = ("segments", 0)


@pytest.mark.parametrize(
    ("path", "fragment"),
    [
        (("segments",), "rating.query: missing field(s) ['segments']"),
        (("query_id",), "rating.query: missing field(s) ['query_id']"),
        (("env_id",), "rating.query: missing field(s) ['env_id']"),
        ((*SEG, "start"), "segment: missing field(s) ['start']"),
        ((*SEG, "actions"), "segment: missing field(s) ['actions']"),
        ((*SEG, "start", "backend"), "start: missing field(s) ['backend']"),
        ((*SEG, "start", "elapsed_steps"), "start: missing field(s) ['elapsed_steps']"),
        ((*SEG, "start", "physics"), "start.physics: required for backend 'mujoco'"),
        (
            (*SEG, "observations", "data"),
            "segment.observations: an array must be a map with exactly dtype, shape and data",
        ),
    ],
)
def test_missing_field(path: tuple[Any, ...], fragment: str) -> None:
    error = expect_decode_error(_tamper(Make.rating_query(), path, delete=True), BAD, fragment)
    assert error.query_id == (None if path == ("query_id",) else "q-1")


@pytest.mark.parametrize(
    ("message", "fragment"),
    [
        (p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, "m"), "error: missing field(s) ['code']"),
        (p.AnswererStatus("a", "e", (), 0.0), "status: missing field(s) ['details']"),
        (
            p.DemonstrationQuery("q", "e", (Make.mujoco_state(),), 5),
            "demonstration.query: missing field(s) ['horizon']",
        ),
    ],
)
def test_missing_field_of_other_kinds(message: Any, fragment: str) -> None:
    wire = to_wire(message)
    del wire[fragment.split("'")[1]]
    expect_decode_error(pack(wire), BAD, fragment)


@pytest.mark.parametrize(
    ("path", "fragment"),
    [
        (("priority",), "rating.query: unknown field(s) ['priority']"),
        ((*SEG, "rewards"), "segment: unknown field(s) ['rewards']"),
        ((*SEG, "start", "qpos"), "start: unknown field(s) ['qpos']"),
        ((*SEG, "observations", "order"), "segment.observations: an array must be a map with exactly"),
    ],
)
def test_unknown_extra_field(path: tuple[Any, ...], fragment: str) -> None:
    expect_decode_error(_tamper(Make.rating_query(), path, 1), BAD, fragment)


@pytest.mark.parametrize(
    ("message", "name"),
    [
        (p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, "m"), "error"),
        (p.AnswererStatus("a", "e", (), 0.0), "status"),
        (p.RatingReply("q", "a", (3,)), "rating.reply"),
        (p.FeedbackRecord("e", Make.rating_query(), p.RatingReply("q-1", "a", (3, 4)), 1.0, 0.5), "record"),
    ],
)
def test_unknown_extra_field_of_other_kinds(message: Any, name: str) -> None:
    wire = to_wire(message)
    wire["extra"] = 0
    expect_decode_error(pack(wire), BAD, f"{name}: unknown field(s) ['extra']")


def test_nested_record_messages_must_not_carry_schema() -> None:
    wire = to_wire(p.FeedbackRecord("e", Make.rating_query(), p.RatingReply("q-1", "a", (3, 4)), 1.0, 0.5))
    wire["reply"]["schema"] = 3
    expect_decode_error(pack(wire), BAD, "rating.reply: unknown field(s) ['schema']")


@pytest.mark.parametrize("delta", [-1, 1, -16])
def test_wrong_array_byte_count(delta: int) -> None:
    wire = to_wire(Make.rating_query())
    array = wire["segments"][0]["observations"]
    array["data"] = array["data"][:delta] if delta < 0 else array["data"] + b"\x00" * delta
    expect_decode_error(pack(wire), BAD, "segment.observations", f"{len(array['data'])} bytes do not fit shape")


def test_array_data_must_be_bin_not_str() -> None:
    wire = to_wire(Make.rating_query())
    wire["segments"][0]["start"]["physics"]["data"] = "\x00" * 56
    expect_decode_error(pack(wire), BAD, "start.physics", "raw bytes")


@pytest.mark.parametrize("dtype", ["|O", "<c8", "<c16", ">f4", ">f8", "<f2", "|u1", "<u8", "|b1", "float32", "f4", ""])
def test_disallowed_dtype(dtype: str) -> None:
    data = _tamper(Make.rating_query(), (*SEG, "observations", "dtype"), dtype)
    expect_decode_error(data, BAD, "segment.observations", f"dtype {dtype!r} not allowed")


@pytest.mark.parametrize(
    ("path", "dtype", "fragment"),
    [
        ((*SEG, "observations"), "<i8", "segment.observations: dtype int64 not allowed"),
        ((*SEG, "start", "physics"), "<i8", "start.physics: dtype int64 not allowed"),
    ],
)
def test_wire_dtype_of_the_wrong_kind_for_the_field(path: tuple[Any, ...], dtype: str, fragment: str) -> None:
    wire = to_wire(Make.rating_query())
    node = wire
    for key in path:
        node = node[key]
    node["dtype"] = dtype
    node["data"] = np.zeros(int(np.prod(node["shape"])), np.int64).tobytes()
    expect_decode_error(pack(wire), BAD, fragment)


def test_pickled_object_array_is_rejected_without_unpickling(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_pickle(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("pickle used")

    payload = pickle.dumps(np.array([{"x": 1}, None], dtype=object))
    monkeypatch.setattr(pickle, "loads", no_pickle)
    wire = to_wire(Make.rating_query())
    wire["segments"][0]["observations"] = {"dtype": "|O", "shape": [2], "data": payload}
    expect_decode_error(pack(wire), BAD, "segment.observations", "'|O' not allowed")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize(("field", "dtype"), [("observations", "<f4"), ("observations", "<f8"), ("actions", "<f4")])
def test_non_finite_values(bad: float, field: str, dtype: str) -> None:
    wire = to_wire(Make.rating_query())
    array = wire["segments"][0][field]
    values = np.frombuffer(array["data"], dtype=array["dtype"]).astype(dtype)
    values[1] = bad
    array.update(dtype=dtype, data=values.tobytes())
    expect_decode_error(pack(wire), BAD, f"segment.{field}: contains NaN or infinite values")


def test_non_finite_physics_and_cluster_reward() -> None:
    wire = to_wire(Make.rating_query())
    physics = wire["segments"][0]["start"]["physics"]
    physics["data"] = np.full(len(physics["data"]) // 8, np.nan).tobytes()
    expect_decode_error(pack(wire), BAD, "start.physics: contains NaN")

    wire = to_wire(p.DescriptionReply("q", "a", (Make.description(),)))
    rewards = wire["descriptions"][0]["rewards"]
    rewards["data"] = np.array([0.1, np.inf]).tobytes()
    expect_decode_error(pack(wire), BAD, "description.rewards: contains NaN or infinite values")


def _set_array(wire_array: dict[str, Any], array: np.ndarray) -> None:
    wire_array.update(dtype=array.dtype.str, shape=list(array.shape), data=array.tobytes())


@pytest.mark.parametrize(
    ("field", "array", "fragment"),
    [
        ("actions", np.zeros((2, 2), "<f4"), "segment: 3 observations but 2 actions"),
        ("actions", np.zeros((4, 2), "<f4"), "segment: 3 observations but 4 actions"),
        ("actions", np.zeros(3, "<f4"), "segment.actions: continuous actions must be (T, act_dim)"),
        ("actions", np.zeros((3, 1, 1), "<f8"), "segment.actions: continuous actions must be (T, act_dim)"),
        ("actions", np.zeros((3, 1), "<i8"), "segment.actions: discrete actions must be (T,)"),
        ("observations", np.zeros(3, "<f4"), "segment.observations: expected (T, *obs_shape)"),
        ("observations", np.zeros((0, 4), "<f4"), "segment: length 0 outside 1-1000"),
        ("observations", np.zeros((1, 1, 1, 1, 1), "<f4"), "segment.observations: shape must be a list of at most 4"),
    ],
)
def test_wrong_shapes(field: str, array: np.ndarray, fragment: str) -> None:
    wire = to_wire(Make.rating_query())
    _set_array(wire["segments"][0][field], array)
    expect_decode_error(pack(wire), BAD, fragment)


def test_segment_longer_than_the_limit() -> None:
    steps = MAX_SEGMENT_STEPS + 1
    wire = to_wire(Make.rating_query())
    _set_array(wire["segments"][0]["observations"], np.zeros((steps, 1), "<f4"))
    _set_array(wire["segments"][0]["actions"], np.zeros((steps, 1), "<f4"))
    expect_decode_error(pack(wire), BAD, f"segment: length {steps} outside 1-{MAX_SEGMENT_STEPS}")


@pytest.mark.parametrize("shape", [[-1, 4], [3, True], [3, 4.0], "3,4", [3, "4"], None])
def test_malformed_shape(shape: Any) -> None:
    data = _tamper(Make.rating_query(), (*SEG, "observations", "shape"), shape)
    expect_decode_error(data, BAD, "segment.observations: shape must be a list")


def test_oversized_payload_is_rejected_before_parsing() -> None:
    header = pack({"schema": 3, "kind": "rating.query", "query_id": "q-1"})
    expect_decode_error(
        header + b"\x00" * (MAX_MESSAGE_BYTES + 1 - len(header)),
        BAD,
        f"message of {MAX_MESSAGE_BYTES + 1} bytes exceeds the limit of {MAX_MESSAGE_BYTES}",
    )
    expect_decode_error(b"\xc0" * (MAX_MESSAGE_BYTES * 2), BAD, "exceeds the limit")


@pytest.mark.parametrize("shape", [[MAX_ARRAY_ELEMENTS + 1, 1], [1001, 2000, 2], [4000, 1001]])
def test_array_declaring_too_many_elements(shape: list[int]) -> None:
    wire = to_wire(Make.rating_query())
    wire["segments"][0]["observations"].update(shape=shape, data=b"")
    n = int(np.prod(shape))
    expect_decode_error(pack(wire), BAD, f"segment.observations: {n} elements exceed the limit of {MAX_ARRAY_ELEMENTS}")


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62 + 1, 4], [2**64 - 1]])
def test_array_shape_product_overflow(shape: list[int]) -> None:
    wire = to_wire(Make.rating_query())
    wire["segments"][0]["observations"].update(shape=shape, data=b"\x00" * 16)
    expect_decode_error(pack(wire), BAD, "segment.observations", "elements exceed the limit")


def test_too_many_items() -> None:
    segment = to_wire(Make.rating_query())["segments"][0]
    wire = to_wire(Make.rating_query())
    wire["segments"] = [segment] * (MAX_ITEMS + 1)
    expect_decode_error(pack(wire), BAD, f"segments: {MAX_ITEMS + 1} items exceed the limit of {MAX_ITEMS}")

    reply = to_wire(p.RatingReply("q", "a", (5,)))
    reply["ratings"] = [5] * (MAX_ITEMS + 1)
    expect_decode_error(pack(reply), BAD, "ratings", "exceed the limit")

    wire["segments"] = [segment] * MAX_ITEMS  # the limit itself is fine
    assert len(p.decode(pack(wire)).segments) == MAX_ITEMS  # type: ignore[union-attr]


def test_query_without_items() -> None:
    expect_decode_error(_tamper(Make.rating_query(), ("segments",), []), BAD, "segments: a query carries 1-256 items")


@pytest.mark.parametrize("rating", [0, 11, -1, 255, 5.0, 5.5, True, "5"])
def test_rating_outside_one_to_ten(rating: Any) -> None:
    data = pack({"schema": 3, "kind": "rating.reply", "query_id": "q", "answerer": "a", "ratings": [3, rating]})
    expect_decode_error(data, BAD, "ratings[1]")


@pytest.mark.parametrize("rating", [1, 10])
def test_rating_bounds_are_inclusive(rating: int) -> None:
    data = pack({"schema": 3, "kind": "rating.reply", "query_id": "q", "answerer": "a", "ratings": [rating]})
    assert p.decode(data).ratings == (rating,)  # type: ignore[union-attr]


@pytest.mark.parametrize("bad_id", ["", "has space", "a/b", "*", "**", "a$b", "é", "x" * 257, 5, None, b"q-1"])
@pytest.mark.parametrize("field", ["query_id", "env_id"])
def test_bad_ids_in_a_query(bad_id: Any, field: str) -> None:
    expect_decode_error(_tamper(Make.rating_query(), (field,), bad_id), BAD, field)


@pytest.mark.parametrize("bad_id", ["", "a b", "a/b", "x" * 257, 3])
def test_bad_answerer_in_a_reply(bad_id: Any) -> None:
    data = pack({"schema": 3, "kind": "rating.reply", "query_id": "q", "answerer": bad_id, "ratings": [1]})
    expect_decode_error(data, BAD, "answerer")


def test_longest_id_is_accepted() -> None:
    data = _tamper(Make.rating_query(), ("query_id",), "x" * 256)
    assert p.decode(data).query_id == "x" * 256  # type: ignore[union-attr]


def test_id_with_trailing_newline_is_rejected() -> None:
    expect_decode_error(_tamper(Make.rating_query(), ("query_id",), "q-1\n"), BAD, "query_id")


def test_query_id_is_not_recovered_when_unreadable() -> None:
    wire = to_wire(Make.rating_query())
    wire.update(schema=5, query_id="x" * 300)
    assert expect_decode_error(pack(wire), p.ErrorCode.SCHEMA_VERSION_MISMATCH).query_id is None
    wire.update(query_id=17)
    assert expect_decode_error(pack(wire), p.ErrorCode.SCHEMA_VERSION_MISMATCH).query_id is None


@pytest.mark.parametrize(
    ("message", "path", "value", "fragment"),
    [
        (
            p.ComparisonReply("q", "a", (p.Preference.FIRST,)),
            ("preferences", 0),
            "better",
            "preference: 'better' is not",
        ),
        (Make.rating_query(), (*SEG, "start", "backend"), "bullet", "start.backend: 'bullet' is not one of"),
        (p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, "m"), ("code",), "oops", "code: 'oops' is not one of"),
        (p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, "m"), ("message",), 3, "message: expected a string"),
        (p.AnswererStatus("a", "e", (), 0.0), ("feedback_types",), ["ranking"], "feedback_types: 'ranking' is not"),
        (p.AnswererStatus("a", "e", (), 0.0), ("details",), [1], "status.details: expected a map"),
        (p.DemonstrationQuery("q", "e", (Make.mujoco_state(),), 5), ("horizon",), 0, "horizon: 0 outside [1, 1000]"),
        (p.DemonstrationQuery("q", "e", (Make.mujoco_state(),), 5), ("horizon",), 1001, "horizon: 1001 outside"),
        (p.DemonstrationQuery("q", "e", (Make.mujoco_state(),), 5), ("horizon",), "5", "horizon: expected an integer"),
        (Make.rating_query(), (*SEG, "start", "elapsed_steps"), -1, "start.elapsed_steps: -1 must be at least 0"),
        (Make.rating_query(), (*SEG, "start", "elapsed_steps"), 1.0, "start.elapsed_steps: expected an integer"),
        (Make.rating_query(), ("segments",), {"0": 1}, "segments: expected a list"),
        (p.CorrectionReply("q", "a", (p.Correction(None),)), ("corrections", 0), {}, "correction: missing field(s)"),
        (
            p.DescriptionReply("q", "a", (Make.description(),)),
            ("descriptions", 0, "assignments"),
            {"dtype": "<i8", "shape": [1], "data": np.array([5], np.int64).tobytes()},
            "description: assignments name clusters [5] that are not described",
        ),
        (
            p.DescriptionReply("q", "a", (Make.description(),)),
            ("descriptions", 0, "sizes"),
            {"dtype": "<i8", "shape": [2], "data": np.array([-3, 1], np.int64).tobytes()},
            "description.sizes: must be non-negative",
        ),
    ],
)
def test_bad_field_values(message: Any, path: tuple[Any, ...], value: Any, fragment: str) -> None:
    expect_decode_error(_tamper(message, path, value), BAD, fragment)


def _preference_reply(*clusters: int) -> p.DescriptivePreferenceReply:
    judged = p.DescriptivePreference(p.Preference.FIRST, Make.description(), Make.description(steps=4), *clusters)
    return p.DescriptivePreferenceReply("q-8", "a1", (judged,))


def test_judged_clusters_travel_only_when_named() -> None:
    regions, sampled = to_wire(_preference_reply()), to_wire(_preference_reply(3, 0))
    assert regions["schema"] == 3 and set(regions["preferences"][0]) == {"preference", "first", "second"}
    named = sampled["preferences"][0]
    assert sampled["schema"] == 4 and (named["first_cluster"], named["second_cluster"]) == (3, 0)
    decoded = p.decode(p.encode(_preference_reply(3, 0)))
    assert isinstance(decoded, p.DescriptivePreferenceReply) and decoded.preferences[0] is not None
    assert (decoded.preferences[0].first_cluster, decoded.preferences[0].second_cluster) == (3, 0)


@pytest.mark.parametrize(
    ("first", "second", "fragment"),
    [
        (3, None, "preference: first_cluster and second_cluster are integers, never nil"),
        (1, 0, "preference.first_cluster: cluster 1 is not among the first description's cluster_ids"),
        (0, 2**40, "preference.second_cluster: cluster 1099511627776 is not among the second description's"),
        (-3, 0, "preference.first_cluster: -3 must be at least 0"),
        (True, 0, "preference.first_cluster: expected an integer, got bool"),
        (0, 3.0, "preference.second_cluster: expected an integer, got float"),
        ("3", 0, "preference.first_cluster: expected an integer, got str"),
        (3, "absent", "first_cluster and second_cluster name the judged cluster of each side: both or neither"),
    ],
)
def test_bad_judged_clusters_are_bad_requests(first: Any, second: Any, fragment: str) -> None:
    wire = to_wire(_preference_reply(3, 0))
    item = wire["preferences"][0]
    item["first_cluster"] = first
    if second == "absent":
        del item["second_cluster"]
    else:
        item["second_cluster"] = second
    expect_decode_error(pack(wire), BAD, fragment)


def test_judged_clusters_need_schema_version_4() -> None:
    wire = to_wire(_preference_reply(3, 0))
    wire["schema"] = 3  # to version 3 they are unknown fields
    error = expect_decode_error(pack(wire), BAD, "schema: version 3 has no first_cluster and second_cluster")
    assert error.query_id == "q-8"
    query = p.DescriptivePreferenceQuery("q-8", "e", ((Make.segment(), Make.segment(seed=1)),))
    record = to_wire(p.FeedbackRecord("e", query, _preference_reply(3, 0), 1.0, 0.5))
    assert record["schema"] == 4
    record["schema"] = 3
    expect_decode_error(pack(record), BAD, "send this message as version 4")


def test_pairs_must_be_two_segments() -> None:
    query = p.ComparisonQuery("q", "e", ((Make.segment(), Make.segment(seed=1)),))
    wire = to_wire(query)
    wire["pairs"][0].append(wire["pairs"][0][0])
    expect_decode_error(pack(wire), BAD, "pairs: each pair must be a list of two segments")


def test_record_must_hold_a_query_and_a_reply() -> None:
    wire = to_wire(p.FeedbackRecord("e", Make.rating_query(), p.RatingReply("q-1", "a", (3, 4)), 1.0, 0.5))
    wire["reply"] = {
        k: v for k, v in to_wire(p.ErrorReply("q-1", "a", p.ErrorCode.INTERNAL, "m")).items() if k != "schema"
    }
    expect_decode_error(pack(wire), BAD, "record: query and reply must be a query and a reply")


def test_deeply_nested_records_raise_decode_error() -> None:
    leaf = msgpack.packb({"kind": "rating.reply", "query_id": "a", "answerer": "b", "ratings": []})
    body = leaf
    for _ in range(1020):
        body = (
            b"\x86"
            + pack("kind")
            + pack("feedback.record")
            + pack("env_id")
            + pack("e")
            + pack("query")
            + body
            + pack("reply")
            + leaf
            + pack("answered_at")
            + pack(0.0)
            + pack("latency_s")
            + pack(0.0)
        )
    with pytest.raises(p.DecodeError):
        p.decode(b"\x87" + pack("schema") + pack(1) + body[1:])


@pytest.mark.parametrize(
    "data",
    [
        pack({"schema": 1, 1: "x", "kind": "rating.reply"}),  # non-string key
        msgpack.packb({"schema": 1, "kind": msgpack.ExtType(1, b"x")}),  # extension types
        b"\xc1",  # the one never-used msgpack byte
    ],
)
def test_msgpack_features_outside_the_protocol(data: bytes) -> None:
    expect_decode_error(data, BAD, "not valid msgpack")


def test_decode_never_unpickles(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []

    def forbidden(name: str) -> Any:
        def fail(*args: Any, **kwargs: Any) -> Any:
            calls.append(name)
            raise AssertionError(f"pickle.{name} called")

        return fail

    for name in ("loads", "load", "Unpickler"):
        monkeypatch.setattr(pickle, name, forbidden(name))
    monkeypatch.setattr(np, "load", forbidden("numpy.load"))
    encoded = [p.encode(build()) for _, build in MESSAGES]
    for data in encoded:
        assert p.decode(data) is not None
    for data in encoded[:6]:  # and on the error paths
        wire = msgpack.unpackb(data)
        wire["extra"] = 1
        with pytest.raises(p.DecodeError):
            p.decode(pack(wire))
    assert calls == []


def test_error_reply_round_trip_of_every_code_is_by_value() -> None:
    for code in p.ErrorCode:
        wire = to_wire(p.ErrorReply("q", "a", code, "m"))
        assert wire["code"] == code.value
        assert p.decode(pack(wire)).code is code  # type: ignore[union-attr]


def test_limits_are_the_documented_ones() -> None:
    assert (MAX_MESSAGE_BYTES, MAX_ITEMS, MAX_SEGMENT_STEPS, MAX_ARRAY_ELEMENTS, MAX_ARRAY_DIMS) == (
        16 * 1024 * 1024,
        256,
        1000,
        4_000_000,
        4,
    )
    assert p.ErrorCode.BAD_REQUEST.value == "bad_request"
    assert {c.value for c in p.ErrorCode} == {
        "bad_request",
        "unsupported_type",
        "schema_version_mismatch",
        "wrong_environment",
        "segment_does_not_replay",
        "action_out_of_range",
        "implausible_state",
        "query_too_costly",
        "no_expert_available",
        "overloaded",
        "internal",
    }
