"""Background threads that yield a contended core: the agent's loop and the answering threads win it."""

from __future__ import annotations

import contextlib
import os
import threading

BACKGROUND_NICE = 10
"""Nice value of background threads (reward training, query planning, cluster re-fits)."""


def lower_priority(nice: int = BACKGROUND_NICE) -> None:
    """Lower the calling thread's CPU priority (Linux nice values are per thread), so that the threads
    that serve (the agent's loop, the answering threads) win a contended core; elsewhere it does nothing."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
