"""Asking any answerer of the protocol (the oracle or a labelling front-end) over Zenoh.

Zenoh does not load-balance queryables on one key, so every answerer has its own keys; the client
finds answerers through their liveliness tokens, reads their status, and picks one per query.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable

import zenoh

from network.zenoh_config import MSGPACK
from protocol import (
    AnswererStatus,
    DecodeError,
    ErrorCode,
    ErrorReply,
    FeedbackType,
    Keys,
    Query,
    Reply,
    decode,
    encode,
)
from protocol.codec import REPLY_CLASSES as _REPLY_TYPES
from protocol.messages import check_id


class NoAnswererError(RuntimeError):
    """No live answerer serves this feedback type for this environment."""


class FeedbackClient:
    """Sends queries to answerers of one environment.

    Args:
        session: an open Zenoh session (the caller closes it).
        env_id: the environment the queries are about.
        namespace: key prefix of the deployment.
        asker: this asker's name, sent as the selector's ``asker`` parameter: answerers share their
            work out per asker (``docs/protocol.md`` § 1, § 6.3). None: the anonymous share.
    """

    def __init__(
        self, session: zenoh.Session, env_id: str, namespace: str = Keys().namespace, asker: str | None = None
    ) -> None:
        self.session = session
        self.env_id = env_id
        self.keys = Keys(namespace)
        self.asker = None if asker is None else check_id("asker", asker)
        self._round_robin = itertools.count()
        self._lock = threading.Lock()
        self._serving: dict[FeedbackType, list[str]] | None = None
        self._serving_at = 0.0

    def answerers(self, timeout: float = 2.0) -> dict[str, AnswererStatus]:
        """Live answerers of this environment and their status, by answerer id."""
        found: dict[str, AnswererStatus] = {}
        for reply in self.session.liveliness().get(self.keys.all_alive(self.env_id), timeout=timeout):
            if reply.ok is None:
                continue
            answerer = self.keys.answerer_of(str(reply.ok.key_expr))
            status = self.status(answerer, timeout)
            if status is not None:
                found[answerer] = status
        return found

    def status(self, answerer: str, timeout: float = 2.0) -> AnswererStatus | None:
        for reply in self.session.get(self.keys.status(self.env_id, answerer), timeout=timeout):
            if reply.ok is not None:
                message = decode(reply.ok.payload.to_bytes())
                if isinstance(message, AnswererStatus):
                    return message
        return None

    def serving(self, timeout: float = 2.0, max_age_s: float = 0.0) -> dict[FeedbackType, list[str]]:
        """The live answerers of each feedback type, sorted; found again once older than ``max_age_s``
        (0: always), else the last ones found (see ``forget``)."""
        with self._lock:
            cached, found_at = self._serving, self._serving_at
        if cached is not None and time.monotonic() - found_at <= max_age_s:
            return cached
        serving: dict[FeedbackType, list[str]] = {}
        for answerer, status in sorted(self.answerers(timeout).items()):
            for served in status.feedback_types:
                serving.setdefault(served, []).append(answerer)
        with self._lock:
            self._serving, self._serving_at = serving, time.monotonic()
        return serving

    def forget(self) -> None:
        """Drop the answerers ``serving`` found: the next call looks again (after a failure)."""
        with self._lock:
            self._serving = None

    def watch_answerers(self, on_appeared: Callable[[str], None]) -> zenoh.Subscriber[None]:
        """Call ``on_appeared(answerer_id)`` whenever an answerer of this environment comes up (or
        back, after a restart or a lost connection); every change also drops what ``serving`` found.

        ``on_appeared`` runs on a Zenoh thread: it must be quick and must not raise. Returns the
        liveliness subscriber (undeclare it before closing the session).
        """

        def changed(sample: zenoh.Sample) -> None:
            self.forget()
            if sample.kind == zenoh.SampleKind.PUT:
                on_appeared(self.keys.answerer_of(str(sample.key_expr)))

        return self.session.liveliness().declare_subscriber(self.keys.all_alive(self.env_id), changed)

    def pick(self, feedback_type: FeedbackType, timeout: float = 2.0, max_age_s: float = 0.0) -> str:
        """An answerer serving ``feedback_type``, round robin over those alive (as ``serving``).

        Raises:
            NoAnswererError: none is alive.
        """
        candidates = self.serving(timeout, max_age_s).get(feedback_type, [])
        if not candidates:
            raise NoAnswererError(f"no live answerer serves {feedback_type.value} for {self.env_id}")
        with self._lock:
            return candidates[next(self._round_robin) % len(candidates)]

    def ask(self, query: Query, answerer: str, timeout: float = 30.0) -> Reply | ErrorReply:
        """Send one query and wait for its reply.

        Returns:
            The reply, or the answerer's ``ErrorReply`` (a Zenoh-level error reply becomes an
            ``ErrorReply`` with code ``internal``).

        Raises:
            NoAnswererError: nothing answers on that key (no reply at all).
            TimeoutError: the answerer did not reply within ``timeout``.
        """
        return self.ask_bytes(encode(query), query.feedback_type, answerer, timeout)

    def ask_bytes(
        self, payload: bytes, feedback_type: FeedbackType, answerer: str, timeout: float = 30.0
    ) -> Reply | ErrorReply:
        """As ``ask``, for already encoded bytes (benchmarks, malformed-input tests)."""
        key = self.keys.query(self.env_id, feedback_type, answerer)
        selector = key if self.asker is None else f"{key}?asker={self.asker}"
        replies = list(self.session.get(selector, payload=payload, encoding=MSGPACK, timeout=timeout))
        if not replies:
            raise NoAnswererError(f"nothing answers on {key}")
        reply = replies[0]
        if reply.ok is None:
            error = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "no reply"
            if "Timeout" in error:
                raise TimeoutError(f"{key} did not reply within {timeout} s")
            return ErrorReply(query_id="unknown", answerer=answerer, code=ErrorCode.INTERNAL, message=error)
        message = decode(reply.ok.payload.to_bytes())
        if not isinstance(message, (ErrorReply, *_REPLY_TYPES)):
            raise DecodeError(f"{key} replied with a {type(message).__name__}, not a reply")
        return message  # type: ignore[return-value]
