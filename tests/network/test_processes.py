"""The server-process harness: servers die with whoever started them, stopping one checks that none
of its group is left, and waiting for one that exits says so."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest

from network import processes
from network.zenoh_config import free_port

SLEEPER = [sys.executable, "-c", "import time; time.sleep(60)"]


def _wait_exit(process: object, timeout_s: float = 10.0) -> int | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        code = process.poll()  # type: ignore[attr-defined]
        if code is not None:
            return int(code)
        time.sleep(0.05)
    return None


def test_a_server_gets_sigterm_when_the_thread_that_started_it_ends(tmp_path: Path) -> None:
    started: list[object] = []
    thread = threading.Thread(target=lambda: started.append(processes.spawn(SLEEPER, log_path=tmp_path / "log")))
    thread.start()
    thread.join()
    assert _wait_exit(started[0]) == -15  # SIGTERM, from the kernel


def test_stop_returns_the_exit_code_once_the_whole_group_is_gone(tmp_path: Path) -> None:
    process = processes.spawn(SLEEPER, log_path=tmp_path / "log")
    assert processes.stop(process, timeout_s=10) == -15
    assert not processes.group_alive(process.pid)


def test_stop_kills_and_reports_workers_that_outlive_the_server(tmp_path: Path) -> None:
    # The leader starts a worker in its group that ignores SIGTERM, then exits at once on SIGTERM itself.
    stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"
    leader = f"import subprocess, sys, time\nsubprocess.Popen([sys.executable, '-c', {stubborn!r}])\ntime.sleep(60)\n"
    process = processes.spawn([sys.executable, "-c", leader], log_path=tmp_path / "log")
    time.sleep(1.0)  # the worker is up
    with pytest.raises(processes.ServerDidNotStop, match="outlived"):
        processes.stop(process, timeout_s=10)
    deadline = time.monotonic() + 10  # killed; the orphan is reaped by whoever adopted it
    while processes.group_alive(process.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not processes.group_alive(process.pid)


def test_waiting_for_a_server_that_exits_says_so(tmp_path: Path) -> None:
    process = processes.spawn([sys.executable, "-c", "raise SystemExit(3)"], log_path=tmp_path / "log")
    with pytest.raises(processes.ServerExited, match="exited with 3"):
        processes.wait_until_answering(f"tcp/127.0.0.1:{free_port()}", "Hopper-v5", process=process, timeout_s=30)


def test_the_commands_name_the_module_and_every_setting(tmp_path: Path) -> None:
    command = processes.oracle_command("Hopper-v5", port=7, answerer_id="a", expert_dir=None, state_dir=tmp_path,
                                       extra=["--beta", "0.1"])  # fmt: skip
    assert command[1:3] == ["-m", "oracle_server.cli"] and "--no-experts" in command
    assert command[-2:] == ["--beta", "0.1"]
    web = processes.labelling_command("Hopper-v5", port=7, web_port=8, answerer_id="b", expert_dir=tmp_path,
                                      state_dir=tmp_path)  # fmt: skip
    assert "labelling_server.cli" in web and web[web.index("--port") + 1] == "8" and str(tmp_path) in web
