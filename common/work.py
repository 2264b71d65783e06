"""Whose work this is: the asker and query a thread is working for, across layers.

The network edge knows who asked (the ``asker`` of the query's selector); the simulation pool
deep below it decides whose work runs next. Rather than thread an argument through every answerer,
the edge opens a ``job`` around answering one query, and the pool reads ``current_job()``: work
is shared out by asker, and whatever of a job is still queued when it ends (answered, refused,
failed) is dropped instead of run for nobody.
"""

from __future__ import annotations

import contextvars
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

ANONYMOUS = ""
"""The asker of queries that do not name one: they share one fair share."""


@dataclass
class Job:
    """The work of answering one query.

    Attributes:
        asker: who asked (``ANONYMOUS`` if they did not say).
        label: what the job is, for logs (the query id).
    """

    asker: str
    label: str = ""
    _ended: threading.Event = field(default_factory=threading.Event, repr=False)

    @property
    def ended(self) -> bool:
        """Whether its query is done with: its queued work is no longer wanted."""
        return self._ended.is_set()

    def end(self) -> None:
        self._ended.set()


_CURRENT: contextvars.ContextVar[Job | None] = contextvars.ContextVar("current_job", default=None)


def current_job() -> Job | None:
    """The job this thread is working for, if one was opened."""
    return _CURRENT.get()


@contextmanager
def job(asker: str, label: str = "") -> Iterator[Job]:
    """Work for ``asker`` within the block; the job ends with it."""
    opened = Job(asker, label)
    token = _CURRENT.set(opened)
    try:
        yield opened
    finally:
        opened.end()
        _CURRENT.reset(token)
