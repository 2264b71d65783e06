"""Error codes carried by error replies, and the exception tree of the protocol."""

from __future__ import annotations

from enum import StrEnum


class ErrorCode(StrEnum):
    """Why a query got an error reply instead of a label.

    The string values are what travels on the wire; they never change meaning.
    """

    BAD_REQUEST = "bad_request"
    """The bytes were not a valid message: malformed msgpack, a missing or mistyped field, a wrong
    shape, a non-finite number, or a payload over the size limits."""
    UNSUPPORTED_TYPE = "unsupported_type"
    """The message kind is unknown, or this answerer does not serve that feedback type."""
    SCHEMA_VERSION_MISMATCH = "schema_version_mismatch"
    """The message's schema version is not one this answerer speaks."""
    WRONG_ENVIRONMENT = "wrong_environment"
    """The query names another environment than the one this answerer holds."""
    SEGMENT_DOES_NOT_REPLAY = "segment_does_not_replay"
    """Restoring a segment's start state and replaying its actions did not reproduce its
    observations (or the state could not be restored at all)."""
    ACTION_OUT_OF_RANGE = "action_out_of_range"
    """A segment's action is one the environment's action space does not hold (continuous: outside
    ``[low, high]``; discrete: not an index). Checked before the segment touches any state."""
    IMPLAUSIBLE_STATE = "implausible_state"
    """A start state restores but holds what the environment never produces: an applied external
    force, a control outside the actuators' range, a toggled constraint, a counter out of range
    (``docs/protocol.md`` § 5.3 lists the checks per backend)."""
    QUERY_TOO_COSTLY = "query_too_costly"
    """The query's simulation cost (items x steps x policies) is over the answerer's per-query cap;
    split it (the message gives the cost and the cap)."""
    NO_EXPERT_AVAILABLE = "no_expert_available"
    """Demonstrations and corrections need expert policies and none are loaded."""
    OVERLOADED = "overloaded"
    """The answerer's queue is full; retry later or elsewhere."""
    INTERNAL = "internal"
    """An unexpected failure inside the answerer; it is logged there and the answerer goes on."""


class ProtocolError(Exception):
    """Base of every error the protocol raises; carries the code an error reply would have."""

    code: ErrorCode = ErrorCode.BAD_REQUEST

    def __init__(self, message: str, code: ErrorCode | None = None, query_id: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.query_id = query_id
        """The id of the query the error is about, when it is known."""

    @property
    def message(self) -> str:
        return str(self.args[0])

    def __reduce__(self) -> tuple[object, ...]:
        # Errors cross process boundaries (simulation workers raise them): rebuild with every field.
        return (type(self), (self.message, self.code, self.query_id))


class DecodeError(ProtocolError):
    """The bytes could not be turned into a valid message (always ``bad_request`` unless a more
    precise code applies, e.g. a schema-version mismatch or an unknown kind)."""


class ValidationError(ProtocolError):
    """A message was constructed with fields that break the schema (shape, dtype, range)."""


class AnswerError(ProtocolError):
    """A well-formed query that this answerer cannot answer (another environment, a type it does not
    serve, a segment that does not replay, no expert): answerers raise it, the service replies with
    its code. The oracle and the labelling server raise the same type."""

    def __init__(self, code: ErrorCode, message: str, query_id: str | None = None) -> None:
        super().__init__(message, code, query_id)

    def __reduce__(self) -> tuple[object, ...]:
        return (type(self), (self.code, self.message, self.query_id))


class ItemError(AnswerError):
    """One item of a query cannot be answered; carries the item's index (its message names it)."""

    def __init__(self, index: int, detail: str, code: ErrorCode = ErrorCode.SEGMENT_DOES_NOT_REPLAY) -> None:
        super().__init__(code, f"item {index}: {detail}")
        self.index = index
        self.detail = detail
        """What is wrong with the item, without its index."""

    def __reduce__(self) -> tuple[object, ...]:
        return (type(self), (self.index, self.detail, self.code))
