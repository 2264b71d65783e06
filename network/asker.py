"""Asking any answerer of the protocol (the oracle or a labelling front-end) over Zenoh.

Zenoh does not load-balance queryables on one key, so every answerer has its own keys; the client
finds answerers through their liveliness tokens, reads their status, and picks one per query.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import cast

import zenoh

from network.trust import TrustedAnswerers, UntrustedAnswererError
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

log = logging.getLogger(__name__)

EVERY_REPLY = zenoh.ConsolidationMode.NONE
"""Replies are not consolidated: Zenoh's default keeps one reply per key, so a second session that
answers on an answerer's key could hide the real reply instead of being refused beside it."""


def replier_zid(reply: zenoh.Reply) -> str | None:
    """The Zenoh id of the session that sent ``reply`` (None where the network does not say)."""
    replier = reply.replier_id
    return None if replier is None else str(replier.zid)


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
        trusted: the answerers believed (``network.trust``); others are never picked, and a reply or
            status from another raises ``UntrustedAnswererError``. None: any.
    """

    def __init__(
        self,
        session: zenoh.Session,
        env_id: str,
        namespace: str = Keys().namespace,
        asker: str | None = None,
        trusted: TrustedAnswerers | None = None,
    ) -> None:
        self.session = session
        self.env_id = env_id
        self.keys = Keys(namespace)
        self.asker = None if asker is None else check_id("asker", asker)
        self.trusted = trusted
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
            if self.trusted is not None and not self.trusted.admits_id(answerer):
                continue  # never picked, never asked for its status
            status = self.status(answerer, timeout)
            if status is not None:
                found[answerer] = status
        return found

    def status(self, answerer: str, timeout: float = 2.0) -> AnswererStatus | None:
        """``answerer``'s status; None if it does not answer (or is not trusted: logged)."""
        key = self.keys.status(self.env_id, answerer)
        for reply in self.session.get(key, timeout=timeout, consolidation=EVERY_REPLY):
            if reply.ok is not None:
                message = decode(reply.ok.payload.to_bytes())
                if isinstance(message, AnswererStatus):
                    if self.trusted is not None and not self.trusted.admits(message.answerer, replier_zid(reply)):
                        log.warning("ignored the status of %s from Zenoh id %s: not in the trusted answerers (%s)",
                                    message.answerer, replier_zid(reply), self.trusted)  # fmt: skip
                        continue  # another session may claim the same id: the real one may be next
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
        replies = list(
            self.session.get(selector, payload=payload, encoding=MSGPACK, timeout=timeout, consolidation=EVERY_REPLY)
        )
        if not replies:
            raise NoAnswererError(f"nothing answers on {key}")
        refused: list[UntrustedAnswererError] = []
        for reply in replies:  # one, unless another session answers on the same key
            try:
                return self._answer_of(reply, key, answerer, timeout)
            except UntrustedAnswererError as error:
                refused.append(error)
        raise refused[-1]

    def _answer_of(self, reply: zenoh.Reply, key: str, answerer: str, timeout: float) -> Reply | ErrorReply:
        if reply.ok is None:
            error = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "no reply"
            if "Timeout" in error:
                raise TimeoutError(f"{key} did not reply within {timeout} s")
            return ErrorReply(query_id="unknown", answerer=answerer, code=ErrorCode.INTERNAL, message=error)
        message = decode(reply.ok.payload.to_bytes())
        if not isinstance(message, (ErrorReply, *_REPLY_TYPES)):
            raise DecodeError(f"{key} replied with a {type(message).__name__}, not a reply")
        answer = cast("Reply | ErrorReply", message)
        if self.trusted is not None:
            # The reply's own name, and the key it was asked on: a trusted name on a rogue's key is a forgery.
            self.trusted.check(answer.answerer, replier_zid(reply), f"a reply on {key}")
            if answer.answerer != answerer:
                raise UntrustedAnswererError(f"a reply on {answerer}'s key names {answer.answerer!r}")
        return answer
