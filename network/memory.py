"""Replies remembered per query, so that the same query gets the same answer.

The teacher's draws are seeded by the query id, but an answer also depends on the live shared
state (the rating window sets the noise width and the ``equal`` threshold; the clusters move): the
same query asked again later could get a different answer, and its segments would enter the shared
state twice. So an answerer remembers each reply under (type, query id, digest of the query's
bytes): a query sent again, within ``max_age_s`` and while its reply is among the last
``max_bytes`` of replies, gets the very same bytes, computed once. A copy that arrives while the
first is still being answered waits for that answer instead of starting another. Errors are not
remembered: what failed may succeed on a retry (an overload, a worker that died).
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

MAX_AGE_S = 3600.0
"""How long a reply is remembered (a learner re-sends a query under its id for as long as its own
deadline; an hour covers any outage it rides out)."""
MAX_BYTES = 64 * 1024 * 1024
"""Most reply bytes remembered (a rating reply is ~100 bytes, 32 demonstrations of 50 steps ~30 KB)."""


@dataclass
class _Entry(Generic[T]):
    future: Future[tuple[T, bytes]]
    at: float
    size: int = 0


class AnswerMemory(Generic[T]):
    """The replies of recent queries, by (type, query id, digest of the query's bytes); thread-safe."""

    def __init__(self, max_bytes: int = MAX_BYTES, max_age_s: float = MAX_AGE_S) -> None:
        self.max_bytes, self.max_age_s = max_bytes, max_age_s
        self._entries: OrderedDict[tuple[str, str, bytes], _Entry[T]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.remembered = 0
        """Queries answered from memory."""

    @staticmethod
    def key(feedback_type: str, query_id: str, payload: bytes) -> tuple[str, str, bytes]:
        return feedback_type, query_id, hashlib.sha256(payload).digest()

    def answer(self, key: tuple[str, str, bytes], compute: Callable[[], tuple[T, bytes]]) -> tuple[T, bytes]:
        """The remembered reply of ``key``, or ``compute()``'s (remembered if it returns).

        Raises:
            whatever ``compute`` raises (also in a copy that waited for it).
        """
        now = time.monotonic()
        with self._lock:
            self._expire(now)
            entry = self._entries.get(key)
            owner = entry is None
            if entry is None:
                entry = self._entries[key] = _Entry(Future(), now)
            else:
                self._entries.move_to_end(key)
                self.remembered += 1
        if not owner:
            return entry.future.result()
        try:
            result = compute()
        except BaseException as error:
            with self._lock:
                if self._entries.get(key) is entry:
                    del self._entries[key]
            entry.future.set_exception(error)
            raise
        entry.future.set_result(result)
        with self._lock:
            if self._entries.get(key) is entry:
                entry.size = len(result[1])
                self._bytes += entry.size
                self._evict()
        return result

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def _expire(self, now: float) -> None:
        while self._entries:
            key, oldest = next(iter(self._entries.items()))
            if now - oldest.at < self.max_age_s or not oldest.future.done():
                return
            self._drop(key)

    def _evict(self) -> None:
        while self._bytes > self.max_bytes and self._entries:
            key, oldest = next(iter(self._entries.items()))
            if not oldest.future.done():
                return
            self._drop(key)

    def _drop(self, key: tuple[str, str, bytes]) -> None:
        self._bytes -= self._entries.pop(key).size
