"""``oracle-server`` and ``labelling-server`` as separate processes, for the integration tests.

Built on the project's one harness (``network.processes``): every server runs in its own process
group and working directory (MuJoCo writes ``MUJOCO_LOG.TXT`` into the working directory), listens
on a free loopback port, and is stopped with SIGTERM: it must then exit with code 0 and leave no
worker process behind, or the test fails with the server's log. Clients connect with multicast
scouting off (``zenoh_config("peer", connect=[...])``) and always close their sessions.
"""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

import protocol as p
from network import processes
from network.zenoh_config import free_port, zenoh_config
from tests.support import TEST_ENV

READY_TIMEOUT_S = 120.0
"""Longest wait for a server to show its liveliness token and answer its status key."""
STOP_TIMEOUT_S = 20.0
"""Longest wait for a server to exit after SIGTERM."""
SMALL_SERVER = ("--clusters", "50", "--calibration-steps", "500", "--calibration-segments", "20")
"""Calibration and clustering small enough for a server to be ready in seconds."""
MAIN_ANSWERER = "it-oracle"
"""Answerer id of the integration tests' module-scoped server."""
DEBUG = ("-X", "faulthandler")
"""SIGABRT on a hang dumps every thread's stack into the server's log."""


@dataclass
class ServerProcess:
    """One running server.

    Attributes:
        process: the server (leader of its own process group, which holds its workers).
        port: the loopback TCP port it listens on.
        answerer_id: its ``--answerer-id``.
        log_path: its stdout and stderr.
        workdir: its working directory; its state directory is ``workdir / "state"``.
    """

    process: subprocess.Popen[bytes]
    port: int
    answerer_id: str
    log_path: Path
    workdir: Path
    env_id: str = TEST_ENV
    web_port: int | None = None
    """The page's port (``labelling-server`` only)."""

    @property
    def web_url(self) -> str:
        return f"http://127.0.0.1:{self.web_port}"

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def log(self, last_lines: int = 80) -> str:
        lines = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(lines[-last_lines:])


def open_session(server: ServerProcess) -> zenoh.Session:
    """A peer session connected to ``server`` only (no scouting); use it in a ``with``."""
    return zenoh.open(zenoh_config("peer", connect=[server.endpoint]))


def start_server(
    workdir: Path, answerer_id: str, *, expert_dir: Path | None, args: Sequence[str] = ("--workers", "2")
) -> ServerProcess:
    """Start ``oracle-server`` for ``TEST_ENV`` on a free port; it is not ready yet (see ``wait_ready``)."""
    workdir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    command = processes.oracle_command(TEST_ENV, port=port, answerer_id=answerer_id, expert_dir=expert_dir,
                                       state_dir=workdir / "state", extra=[*SMALL_SERVER, *args],
                                       interpreter_options=DEBUG)  # fmt: skip
    log_path = workdir / "server.log"
    process = processes.spawn(command, log_path=log_path, cwd=workdir)
    return ServerProcess(process, port, answerer_id, log_path, workdir)


def start_labelling_server(
    workdir: Path, answerer_id: str, *, env_id: str = TEST_ENV, expert_dir: Path | None, args: Sequence[str] = ()
) -> ServerProcess:
    """Start ``labelling-server`` on free Zenoh and web ports (not ready yet: see ``wait_ready``)."""
    workdir.mkdir(parents=True, exist_ok=True)
    port, web_port = free_port(), free_port()
    command = processes.labelling_command(env_id, port=port, web_port=web_port, answerer_id=answerer_id,
                                          expert_dir=expert_dir, state_dir=workdir / "state",
                                          extra=[*SMALL_SERVER, *args], interpreter_options=DEBUG)  # fmt: skip
    log_path = workdir / "server.log"
    process = processes.spawn(command, log_path=log_path, cwd=workdir)
    return ServerProcess(process, port, answerer_id, log_path, workdir, env_id, web_port)


def wait_ready(server: ServerProcess, timeout: float = READY_TIMEOUT_S) -> p.AnswererStatus:
    """Wait until the server answers its status key; fail with its log if it dies or is late."""
    try:
        return processes.wait_until_answering(server.endpoint, server.env_id, answerer_id=server.answerer_id,
                                              process=server.process, timeout_s=timeout)  # fmt: skip
    except processes.ServerExited as error:
        pytest.fail(f"{error}:\n{server.log()}")
    except TimeoutError as error:
        with contextlib.suppress(processes.ServerDidNotStop):
            processes.stop(server.process, STOP_TIMEOUT_S)
        pytest.fail(f"{error}:\n{server.log()}")


def stop_server(server: ServerProcess, timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM the server and return its exit code; fail if it hangs or leaves workers behind."""
    try:
        return processes.stop(server.process, timeout)
    except processes.ServerDidNotStop as error:
        pytest.fail(f"{error}:\n{server.log(last_lines=200)}")


@contextlib.contextmanager
def running_server(
    workdir: Path, answerer_id: str, *, expert_dir: Path | None, args: Sequence[str] = ("--workers", "2")
) -> Iterator[ServerProcess]:
    """A ready ``oracle-server``; on exit it is stopped with SIGTERM and must exit with code 0."""
    with _running(start_server(workdir, answerer_id, expert_dir=expert_dir, args=args)) as server:
        yield server


@contextlib.contextmanager
def running_labelling_server(
    workdir: Path, answerer_id: str, *, env_id: str = TEST_ENV, expert_dir: Path | None, args: Sequence[str] = ()
) -> Iterator[ServerProcess]:
    """A ready ``labelling-server``; on exit it is stopped with SIGTERM and must exit with code 0."""
    with _running(start_labelling_server(workdir, answerer_id, env_id=env_id, expert_dir=expert_dir,
                                         args=args)) as server:  # fmt: skip
        yield server


@contextlib.contextmanager
def _running(server: ServerProcess) -> Iterator[ServerProcess]:
    try:
        wait_ready(server)
        yield server
    finally:
        code = stop_server(server)
    assert code == 0, f"the server exited with {code} after SIGTERM:\n{server.log()}"
