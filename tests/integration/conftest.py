"""Fixtures of the integration tests: one ``oracle-server`` process per module, a session and a
client connected to it, and segments that replay (the harness is ``tests.support.servers``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

import protocol as p
from network.asker import FeedbackClient
from simulation.segments import random_segments
from tests.support import TEST_ENV
from tests.support.servers import MAIN_ANSWERER, ServerProcess, open_session, running_server

# --- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def oracle(tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """The module's server: tiny experts, two workers, small calibration, id ``MAIN_ANSWERER``."""
    workdir = tmp_path_factory.mktemp("oracle")
    with running_server(workdir, MAIN_ANSWERER, expert_dir=tiny_expert_dir) as server:
        yield server


@pytest.fixture(scope="module")
def session(oracle: ServerProcess) -> Iterator[zenoh.Session]:
    with open_session(oracle) as opened:
        yield opened


@pytest.fixture(scope="module")
def client(session: zenoh.Session) -> FeedbackClient:
    return FeedbackClient(session, TEST_ENV)


@pytest.fixture(scope="session")
def segments() -> list[p.Segment]:
    """Four segments of random behaviour in ``TEST_ENV`` that replay, each 8-20 steps long."""
    found = [s for s in random_segments(TEST_ENV, 12, 20, seed=7) if len(s) >= 8]
    assert len(found) >= 4, [len(s) for s in found]
    return found[:4]
