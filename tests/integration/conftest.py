"""``oracle-server`` as a separate process, and Zenoh sessions that talk to it over 127.0.0.1.

Every server here is started with ``sys.executable -m oracle_server.cli`` in its own process group
and working directory (MuJoCo writes ``MUJOCO_LOG.TXT`` into the working directory), listens on a
free loopback port, and is stopped with SIGTERM: it must then exit with code 0 and leave no worker
process behind. Clients connect with multicast scouting off
(``zenoh_config("peer", connect=[...])``) and always close their sessions (``with zenoh.open``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

import protocol as p
from oracle_server.ask import random_segments
from oracle_server.cli import server_command
from oracle_server.client import FeedbackClient
from oracle_server.transport import zenoh_config
from tests.conftest import TEST_ENV, free_port

READY_TIMEOUT_S = 120.0
"""Longest wait for a server to show its liveliness token and answer its status key."""
STOP_TIMEOUT_S = 20.0
"""Longest wait for a server to exit after SIGTERM."""
SMALL_SERVER = ("--clusters", "50", "--calibration-steps", "500", "--calibration-segments", "20")
"""Calibration and clustering small enough for a server to be ready in seconds."""
MAIN_ANSWERER = "it-oracle"
"""Answerer id of the module-scoped server."""


@dataclass
class ServerProcess:
    """One running ``oracle-server``.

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
    command = server_command(
        TEST_ENV,
        port=port,
        answerer_id=answerer_id,
        expert_dir=expert_dir,
        state_dir=workdir / "state",
        extra=[*SMALL_SERVER, *args],
        interpreter_options=["-X", "faulthandler"],  # SIGABRT on a hang dumps every thread's stack into the log
    )
    return ServerProcess(_spawn(command, workdir), port, answerer_id, workdir / "server.log", workdir)


def _spawn(command: list[str], workdir: Path) -> subprocess.Popen[bytes]:
    with (workdir / "server.log").open("wb") as log:
        return subprocess.Popen(
            command,
            cwd=workdir,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def start_labelling_server(
    workdir: Path,
    answerer_id: str,
    *,
    env_id: str = TEST_ENV,
    expert_dir: Path | None,
    args: Sequence[str] = (),
) -> ServerProcess:
    """Start ``labelling-server`` on free Zenoh and web ports (not ready yet: see ``wait_ready``)."""
    workdir.mkdir(parents=True, exist_ok=True)
    port, web_port = free_port(), free_port()
    command = [
        sys.executable,
        "-X",
        "faulthandler",
        "-m",
        "labelling_server.cli",
        "--env",
        env_id,
        "--state-dir",
        str(workdir / "state"),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--answerer-id",
        answerer_id,
        "--port",
        str(web_port),
        *SMALL_SERVER,
        *args,
    ]
    command += ["--no-experts"] if expert_dir is None else ["--expert-dir", str(expert_dir)]
    process = _spawn(command, workdir)
    return ServerProcess(process, port, answerer_id, workdir / "server.log", workdir, env_id, web_port)


@contextlib.contextmanager
def running_labelling_server(
    workdir: Path, answerer_id: str, *, env_id: str = TEST_ENV, expert_dir: Path | None, args: Sequence[str] = ()
) -> Iterator[ServerProcess]:
    """A ready labelling server; on exit it is stopped with SIGTERM and must exit with code 0."""
    server = start_labelling_server(workdir, answerer_id, env_id=env_id, expert_dir=expert_dir, args=args)
    try:
        wait_ready(server)
        yield server
    finally:
        code = stop_server(server)
    assert code == 0, f"labelling-server exited with {code} after SIGTERM:\n{server.log()}"


def _listening(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def wait_ready(server: ServerProcess, timeout: float = READY_TIMEOUT_S) -> p.AnswererStatus:
    """Wait until ``FeedbackClient.answerers()`` lists the server; fail with its log if it dies.

    A Zenoh peer that connects before the port listens backs off for seconds between retries, so
    the session is opened only once the port accepts connections.
    """
    deadline = time.monotonic() + timeout

    def check() -> None:
        if server.process.poll() is not None:
            pytest.fail(f"oracle-server exited with {server.process.returncode} before it was ready:\n{server.log()}")
        if time.monotonic() > deadline:
            stop_server(server)
            pytest.fail(f"oracle-server not ready after {timeout} s:\n{server.log()}")

    while not _listening(server.port):
        check()
        time.sleep(0.2)
    with open_session(server) as session:
        client = FeedbackClient(session, server.env_id)
        while True:
            check()
            found = client.answerers(timeout=2.0)
            if server.answerer_id in found:
                return found[server.answerer_id]
            time.sleep(0.2)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - a recycled group id of another user
        return False
    return True


def stop_server(server: ServerProcess, timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM the server and return its exit code; kill its process group and fail if it hangs or
    leaves worker processes behind."""
    process = server.process
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        code = process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)  # faulthandler writes the stacks, then the process dies
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(5)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        pytest.fail(
            f"oracle-server did not exit within {timeout} s of SIGTERM (aborted):\n{server.log(last_lines=200)}"
        )
    # The workers are in the server's process group: they must be gone soon after it.
    deadline = time.monotonic() + 5.0
    while _group_alive(process.pid):
        if time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            pytest.fail(f"worker processes of oracle-server outlived it (killed):\n{server.log()}")
        time.sleep(0.1)
    return code


@contextlib.contextmanager
def running_server(
    workdir: Path, answerer_id: str, *, expert_dir: Path | None, args: Sequence[str] = ("--workers", "2")
) -> Iterator[ServerProcess]:
    """A ready server; on exit it is stopped with SIGTERM and must exit with code 0."""
    server = start_server(workdir, answerer_id, expert_dir=expert_dir, args=args)
    try:
        wait_ready(server)
        yield server
    finally:
        code = stop_server(server)
    assert code == 0, f"oracle-server exited with {code} after SIGTERM:\n{server.log()}"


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


# --- raw wire helpers --------------------------------------------------------------------------


def to_wire(message: p.Message) -> dict[str, Any]:
    """The message as the plain msgpack map it travels as (``schema`` included), to tamper with."""
    wire: dict[str, Any] = msgpack.unpackb(p.encode(message), raw=False)
    return wire


def pack(wire: Any) -> bytes:
    """Msgpack bytes of any structure, including ones the codec refuses to encode."""
    data: bytes = msgpack.packb(wire, use_bin_type=True)
    return data


def wire_array(array: np.ndarray) -> dict[str, Any]:
    """An array map as the codec writes it, without the codec's checks (so NaN and inf pass)."""
    little = array.astype(array.dtype.newbyteorder("<"))
    return {"dtype": little.dtype.str, "shape": list(array.shape), "data": little.tobytes()}
