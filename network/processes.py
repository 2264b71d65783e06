"""One harness for server processes: start an answerer, wait until it answers, stop it and its workers.

The demos, the benchmarks and the tests all start ``oracle-server`` or ``labelling-server`` this way.
A server runs in its own process group (its simulation workers join it), so stopping it can check
that nothing of it is left; and it gets SIGTERM if the thread that started it dies, so a server never
outlives whoever started it, even after a ``kill -9``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from network.asker import FeedbackClient
from network.zenoh_config import zenoh_config
from protocol import AnswererStatus

READY_TIMEOUT_S = 300.0
"""Default longest wait for a server to answer its status key (a first start calibrates)."""
STOP_TIMEOUT_S = 30.0
"""Default longest wait for a server to exit after SIGTERM."""
GROUP_EXIT_S = 5.0
"""Longest wait for a stopped server's workers to follow it."""
_PR_SET_PDEATHSIG = 1


class ServerExited(RuntimeError):
    """The server exited before it answered."""


class ServerDidNotStop(RuntimeError):
    """The server did not exit after SIGTERM, or left processes behind (they were killed)."""


def oracle_command(
    env_id: str,
    *,
    port: int,
    answerer_id: str,
    expert_dir: Path | None,
    state_dir: Path,
    extra: Sequence[str] = (),
    interpreter_options: Sequence[str] = (),
) -> list[str]:
    """The command line of an ``oracle-server`` listening on 127.0.0.1:``port``.

    Args:
        expert_dir: None starts it without experts.
        extra: further ``oracle-server`` options.
        interpreter_options: options of the Python interpreter itself, e.g. ``["-X", "faulthandler"]``.
    """
    return _server_command("oracle_server.cli", env_id, port, answerer_id, expert_dir, state_dir, extra,
                           interpreter_options)  # fmt: skip


def labelling_command(
    env_id: str,
    *,
    port: int,
    web_port: int,
    answerer_id: str,
    expert_dir: Path | None,
    state_dir: Path,
    extra: Sequence[str] = (),
    interpreter_options: Sequence[str] = (),
) -> list[str]:
    """The command line of a ``labelling-server`` on Zenoh port ``port`` and web port ``web_port``."""
    extra = ["--port", str(web_port), *extra]
    return _server_command("labelling_server.cli", env_id, port, answerer_id, expert_dir, state_dir, extra,
                           interpreter_options)  # fmt: skip


def _server_command(
    module: str,
    env_id: str,
    port: int,
    answerer_id: str,
    expert_dir: Path | None,
    state_dir: Path,
    extra: Sequence[str],
    interpreter_options: Sequence[str],
) -> list[str]:
    command = [sys.executable, *interpreter_options, "-m", module, "--env", env_id, "--state-dir", str(state_dir),
               "--listen", f"tcp/127.0.0.1:{port}", "--answerer-id", answerer_id]  # fmt: skip
    command += ["--no-experts"] if expert_dir is None else ["--expert-dir", str(expert_dir)]
    return [*command, *extra]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError, AttributeError):  # Linux only; elsewhere the stop in `finally` must do
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def spawn(command: Sequence[str], *, log_path: Path | None = None, cwd: Path | None = None) -> subprocess.Popen[bytes]:
    """Start a server in its own process group, its output in ``log_path`` (None: this terminal's).

    It gets SIGTERM when the thread that called this dies (``PR_SET_PDEATHSIG``): call it from a
    thread that lives as long as the server should.
    """
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if log_path is None:
        return subprocess.Popen(command, cwd=cwd, stdin=subprocess.DEVNULL, start_new_session=True, env=env,
                                preexec_fn=_die_with_parent)  # fmt: skip
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("ab") as log:
        return subprocess.Popen(command, cwd=cwd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, env=env, preexec_fn=_die_with_parent)  # fmt: skip


def listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port``."""
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def wait_until_answering(
    endpoint: str,
    env_id: str,
    *,
    answerer_id: str | None = None,
    process: subprocess.Popen[bytes] | None = None,
    timeout_s: float = READY_TIMEOUT_S,
) -> AnswererStatus:
    """Wait until an answerer for ``env_id`` (``answerer_id``, if given) answers its status key on
    ``endpoint``, and return its status.

    A Zenoh peer that connects before the port listens backs off for seconds between retries, so
    for a loopback TCP endpoint the session opens only once the port accepts connections.

    Raises:
        ServerExited: ``process`` exited first.
        TimeoutError: nobody answered within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s

    def check() -> None:
        if process is not None and process.poll() is not None:
            raise ServerExited(f"the server exited with {process.returncode} before it answered on {endpoint}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"no answerer for {env_id} on {endpoint} within {timeout_s:.0f} s")

    port = _loopback_port(endpoint)
    while port is not None and not listening(port):
        check()
        time.sleep(0.2)
    with zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:
        client = FeedbackClient(session, env_id)
        while True:
            check()
            found = client.answerers(timeout=2.0)
            if answerer_id is None and found:
                return next(iter(found.values()))
            if answerer_id in found:
                return found[answerer_id]
            time.sleep(0.2)


def _loopback_port(endpoint: str) -> int | None:
    prefix = "tcp/127.0.0.1:"
    return int(endpoint[len(prefix) :]) if endpoint.startswith(prefix) else None


def group_alive(pgid: int) -> bool:
    """Whether any process of the group ``pgid`` still runs."""
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):  # gone, or a recycled id of another user
        return False
    return True


def stop(process: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM a server started by ``spawn`` and return its exit code once it and its workers are gone.

    Raises:
        ServerDidNotStop: it did not exit within ``timeout_s`` (it got SIGABRT, which makes a server
            run with ``-X faulthandler`` write its threads' stacks, then its group was killed), or its
            workers outlived it by ``GROUP_EXIT_S`` (killed).
    """
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        code = process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(5)
        _kill_group(process.pid)
        process.wait()
        raise ServerDidNotStop(f"the server did not exit within {timeout_s:.0f} s of SIGTERM (aborted)") from None
    deadline = time.monotonic() + GROUP_EXIT_S
    while group_alive(process.pid):
        if time.monotonic() > deadline:
            _kill_group(process.pid)
            raise ServerDidNotStop("worker processes outlived the server (killed)")
        time.sleep(0.1)
    return code


def _kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signal.SIGKILL)


def stop_and_report(process: subprocess.Popen[bytes], name: str) -> bool:
    """``stop`` for command-line tools: whether ``name`` exited cleanly, saying on stderr why not."""
    try:
        code = stop(process)
    except ServerDidNotStop as error:
        print(f"{name}: {error}", file=sys.stderr)
        return False
    if code != 0:
        print(f"{name} exited with {code}", file=sys.stderr)
    return code == 0
