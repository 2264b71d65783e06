"""The error tree: answerers' errors are protocol errors, and every error survives pickling (simulation
workers raise them in other processes)."""

from __future__ import annotations

import pickle

import pytest

import protocol as p


@pytest.mark.parametrize(
    "error",
    [
        p.ProtocolError("plain", p.ErrorCode.OVERLOADED, "q-1"),
        p.DecodeError("bytes", p.ErrorCode.SCHEMA_VERSION_MISMATCH, "q-2"),
        p.ValidationError("shape"),
        p.AnswerError(p.ErrorCode.WRONG_ENVIRONMENT, "other env", "q-3"),
        p.ItemError(4, "does not replay", p.ErrorCode.NO_EXPERT_AVAILABLE),
    ],
    ids=lambda e: type(e).__name__,
)
def test_every_error_keeps_its_fields_through_pickling(error: p.ProtocolError) -> None:
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is type(error)
    assert (again.code, again.message, again.query_id) == (error.code, error.message, error.query_id)
    assert str(again) == str(error)


def test_an_item_error_is_an_answer_error_that_names_its_item() -> None:
    error = p.ItemError(2, "start state does not restore")
    assert isinstance(error, p.AnswerError) and isinstance(error, p.ProtocolError)
    assert error.code is p.ErrorCode.SEGMENT_DOES_NOT_REPLAY
    assert (error.index, error.detail) == (2, "start state does not restore")
    assert error.message == "item 2: start state does not restore"
    again = pickle.loads(pickle.dumps(error))
    assert (again.index, again.detail) == (2, "start state does not restore")
