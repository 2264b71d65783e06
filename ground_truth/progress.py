"""Progress lines of the long start-up steps (calibration, expert loading, clustering).

Building a world can take minutes (calibrating highway-fast-v0's rating bins took 10): each long
step says what it does when it starts, how far it has come every ``PROGRESS_EVERY_S`` seconds (a
count where there is one: "calibrating the rating bins: 1,200/4,000 steps from 2 policies (30 %),
8 s"), and when it is done. The lines go to the caller's ``progress`` (the oracle's and the
labelling server's log, at INFO).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from types import TracebackType

PROGRESS_EVERY_S = 5.0
"""Seconds between two progress lines of one step."""


class ProgressReport:
    """Says how far a long step has come, from a thread of its own while the step runs (use it in a
    ``with``: a line at the start, one every ``every_s`` seconds, and one at the end).

    Args:
        progress: where the lines go (e.g. ``log.info``); called from the reporting thread too.
        what: the step, in words ("calibrating the rating bins").
        total: how much there is to do, in ``unit`` (None: no count, the lines say the time only).
        unit: what ``total`` counts ("steps from 5 policies").
        done: how much is done so far (read from the reporting thread; None: no count).
        every_s: seconds between lines (None: ``PROGRESS_EVERY_S``, read now).

    Raises:
        ValueError: ``every_s`` not positive, or a ``total`` without ``done``.
    """

    def __init__(
        self,
        progress: Callable[[str], None],
        what: str,
        *,
        total: int | None = None,
        unit: str = "",
        done: Callable[[], int] | None = None,
        every_s: float | None = None,
    ) -> None:
        every_s = PROGRESS_EVERY_S if every_s is None else every_s
        if not every_s > 0:
            raise ValueError(f"progress lines every {every_s} s: give a positive interval")
        if total is not None and done is None:
            raise ValueError("a progress count needs a done() to read it from")
        self.progress, self.what, self.total, self.unit, self.done = progress, what, total, unit, done
        self.every_s = every_s
        self._started = time.monotonic()
        self._finished = threading.Event()
        self._thread: threading.Thread | None = None

    def line(self) -> str:
        """Where the step is now, in words."""
        elapsed = time.monotonic() - self._started
        if self.total is None or self.done is None:
            return f"{self.what}: {elapsed:.0f} s"
        done = min(self.done(), self.total)
        percent = 100 * done / self.total if self.total else 100.0
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.what}: {done:,}/{self.total:,}{unit} ({percent:.0f} %), {elapsed:.0f} s"

    def __enter__(self) -> ProgressReport:
        self._started = time.monotonic()
        self.progress(self.line() if self.total is not None else f"{self.what} ...")
        self._thread = threading.Thread(target=self._report, name="progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self._finished.set()
        if self._thread is not None:
            self._thread.join()
        elapsed = time.monotonic() - self._started
        if kind is None:
            self.progress(f"{self.what}: done in {elapsed:.0f} s")
        else:
            self.progress(f"{self.what}: failed after {elapsed:.0f} s ({kind.__name__})")

    def _report(self) -> None:
        while not self._finished.wait(self.every_s):
            self.progress(self.line())
