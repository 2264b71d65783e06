"""Fixtures of the learner's unit tests, and the oracle its process tests run against."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
import zenoh

from network.zenoh_config import free_port, zenoh_config
from tests.support.servers import ServerProcess, running_server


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


@pytest.fixture(scope="module")
def oracle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """An ``oracle-server`` with no experts (it serves the types that need none), for a module's
    ``learner-client`` processes; stopped with SIGTERM after the module, it must exit with 0."""
    with running_server(tmp_path_factory.mktemp("oracle"), "learner-oracle", expert_dir=None) as server:
        yield server
