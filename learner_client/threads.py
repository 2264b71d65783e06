"""Helpers for the learner's background threads."""

from __future__ import annotations

import contextlib
import os
import threading

BACKGROUND_NICE = 10
"""Nice value of the learner's background threads (reward training, query planning)."""


def lower_priority(nice: int = BACKGROUND_NICE) -> None:
    """Lower the calling thread's CPU priority (Linux nice values are per thread), so the agent's
    thread wins a contended core; elsewhere it does nothing."""
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
