"""A stop asked for by SIGTERM or SIGINT: the run ends in order instead of dying where it stands.

Whenever the signal comes (setting up, training, waiting on the feedback process), training ends at
the next step, the run is checkpointed and summarised, the feedback process is stopped (killed if
it is not gone ``FEEDBACK_STOP_S`` after the signal) and ``learner-client`` exits with 0, within
``EXIT_WITHIN_S`` of the signal; the same command then resumes the run. Before that, while the
command still imports torch and SB3, there is nothing to save: a signal ends it at once, with 0.
Free of torch and SB3 itself, so the command line installs it before it imports them.
"""

from __future__ import annotations

import contextlib
import math
import signal
import threading
import time
from collections.abc import Iterator
from types import FrameType

EXIT_WITHIN_S = 10.0
"""The promise: from the signal to the process's exit."""
FEEDBACK_STOP_S = 6.0
"""From the signal until the feedback process must be gone (it is killed then); the rest of
``EXIT_WITHIN_S`` covers the last training step, the checkpoint, the summary and the exit."""
SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StoppedEarly(BaseException):
    """Raised by the signal handler inside ``StopRequest.interrupting``: nothing is there to save yet.

    A ``BaseException``, as ``KeyboardInterrupt`` is, so that no ``except Exception`` swallows it.
    """


class StopRequest:
    """Whether, and since when, the run was asked to stop.

    The handler only records the signal and the time: it runs between two bytecodes of the main
    thread, which may hold any lock at that moment, so it takes none (``threading.Event.set`` would).
    """

    def __init__(self) -> None:
        self.at: float | None = None
        """``time.monotonic()`` at the first request; None while none came."""
        self.signal: signal.Signals | None = None
        """The signal that asked (None: asked directly)."""
        self._interrupting = False

    @property
    def requested(self) -> bool:
        return self.at is not None

    def request(self, signum: int | None = None) -> None:
        """Ask for the stop (the signal handler calls this); a later request changes nothing."""
        if self.at is None:
            self.signal = signal.Signals(signum) if signum is not None else None
            self.at = time.monotonic()

    def deadline(self, within_s: float) -> float:
        """``within_s`` after the request, on ``time.monotonic()``'s clock; infinity while none came."""
        return math.inf if self.at is None else self.at + within_s

    def describe(self) -> str:
        return self.signal.name if self.signal is not None else "request"

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopRequest]:
        """SIGTERM and SIGINT call ``request`` inside the block; the previous handlers come back
        after it. Python runs signal handlers on its main thread only: elsewhere this does nothing."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {sig: signal.signal(sig, self._on_signal) for sig in SIGNALS}
        try:
            yield self
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @contextlib.contextmanager
    def interrupting(self) -> Iterator[None]:
        """Inside the block a signal also raises ``StoppedEarly`` where the main thread is: for work
        that leaves nothing to save, such as importing torch and SB3 (seconds on a busy machine)."""
        if self.requested:
            raise StoppedEarly(self.describe())
        self._interrupting = True
        try:
            yield
        finally:
            self._interrupting = False

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.request(signum)
        if self._interrupting:
            self._interrupting = False
            raise StoppedEarly(self.describe())
