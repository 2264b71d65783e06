"""Fixtures of the learner's unit tests."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

from network.zenoh_config import free_port, zenoh_config


@pytest.fixture
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peer sessions connected over loopback: (learner, answerer)."""
    port = free_port()
    with (
        zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])) as answerer_side,
        zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as learner_side,
    ):
        time.sleep(0.5)  # let the peers connect
        yield learner_side, answerer_side
