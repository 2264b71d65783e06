"""The fast decoder (msgspec Structs) against the checking decoder, which defines what is valid.

The fast path may refuse a valid message (it then costs only speed: ``decode`` falls back), but it
must never accept anything the checking decoder refuses, nor decode anything differently.
"""

from __future__ import annotations

import copy
import random
from collections.abc import Iterator
from typing import Any, get_args

import msgpack
import msgspec
import pytest

import protocol as p
from protocol import wire_structs
from protocol.arrays import WIRE_DTYPES
from protocol.codec import _checked_decode
from tests.support.messages import MESSAGES, assert_same, pack, to_wire

pytestmark = pytest.mark.skipif(not wire_structs.USABLE, reason="the fast path needs a little-endian host")

STRANGE_VALUES: list[Any] = [None, True, 0, -1, 2**40, 1.5, float("nan"), "x", "", b"x", [], [1], {}, {"a": 1}]
"""What a field is replaced by: every msgpack type, and edge values of the common ones."""


def _agree(data: bytes) -> bool:
    """Whether the fast path accepted ``data``; fails if it accepted what the checks refuse or
    decoded it differently."""
    try:
        fast = wire_structs.decode_valid(data)
    except Exception:
        return False
    try:
        checked = _checked_decode(data)
    except p.DecodeError as error:
        pytest.fail(f"the fast path accepted what the checking decoder refuses ({error.message})")
    assert_same(checked, fast)
    return True


def _paths(wire: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield path
    if isinstance(wire, dict):
        for key, value in wire.items():
            yield from _paths(value, (*path, key))
    elif isinstance(wire, list):
        for i, value in enumerate(wire):
            yield from _paths(value, (*path, i))


def _variants(wire: dict[str, Any]) -> Iterator[Any]:
    """Every field replaced by each strange value, removed, or joined by an unknown sibling."""
    for path in _paths(wire):
        if not path:
            continue
        *parents, last = path
        for value in STRANGE_VALUES:
            variant = copy.deepcopy(wire)
            container = variant
            for key in parents:
                container = container[key]
            container[last] = value
            yield variant
        variant = copy.deepcopy(wire)
        container = variant
        for key in parents:
            container = container[key]
        if isinstance(container, dict):
            del container[last]
            yield variant
            grown = copy.deepcopy(wire)
            target = grown
            for key in parents:
                target = target[key]
            target["unknown_field"] = 1
            yield grown


@pytest.mark.parametrize(("name", "build"), MESSAGES, ids=[name for name, _ in MESSAGES])
def test_valid_messages_take_the_fast_path_and_decode_the_same(name: str, build: Any) -> None:
    message = build()
    data = p.encode(message)
    if isinstance(message, p.AnswererStatus):
        with pytest.raises(Exception):  # noqa: B017 (status messages are left to the checking decoder)
            wire_structs.decode_valid(data)
        return
    assert _agree(data), f"{name}: the fast path refused a valid message"
    assert_same(message, p.decode(data))


@pytest.mark.parametrize(("name", "build"), MESSAGES, ids=[name for name, _ in MESSAGES])
def test_every_tampered_field_is_judged_as_the_checks_judge_it(name: str, build: Any) -> None:
    wire = to_wire(build())
    judged = [_agree(pack(variant)) for variant in _variants(wire)]
    assert len(judged) > 50 and not all(judged)


@pytest.mark.parametrize("seed", range(4))
def test_flipped_bytes_are_judged_as_the_checks_judge_them(seed: int) -> None:
    rng = random.Random(seed)
    originals = [p.encode(build()) for _, build in MESSAGES]
    accepted = 0
    for _ in range(400):
        data = bytearray(rng.choice(originals))
        for _ in range(rng.randint(1, 3)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        accepted += _agree(bytes(data))
    assert accepted < 400


def test_records_inside_records_and_schemas_inside_records_are_refused() -> None:
    record = next(build() for name, build in MESSAGES if name.startswith("feedback.record"))
    wire = to_wire(record)
    wire["query"]["schema"] = p.SCHEMA_VERSION
    assert not _agree(pack(wire))
    wire = to_wire(record)
    wire["query"] = copy.deepcopy(wire)
    assert not _agree(msgpack.packb(wire, use_bin_type=True))


def test_a_repeated_key_keeps_its_last_value_on_both_paths() -> None:
    """Repeated keys are not defined by the spec (§ 3.1); the reference decoder's two paths agree."""
    message = p.RatingReply("q-1", "a1", (3,))
    packer = msgpack.Packer(use_bin_type=True)
    pairs = [*to_wire(message).items(), ("answerer", "a2")]
    data = packer.pack_map_header(len(pairs)) + b"".join(packer.pack(k) + packer.pack(v) for k, v in pairs)
    assert _agree(data)
    assert p.decode(data) == p.RatingReply("q-1", "a2", (3,))


def test_the_fast_path_knows_exactly_the_wire_dtypes() -> None:
    (dtype,) = [f.type for f in msgspec.structs.fields(wire_structs.WireArray) if f.name == "dtype"]
    assert set(get_args(dtype)) == set(WIRE_DTYPES)
