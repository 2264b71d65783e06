"""No orphans, ever (issue 14): when a server's main process dies by any signal, ``kill -9``
included, its simulation workers and helper processes (the multiprocessing resource tracker) exit
within seconds. Each holds ~370 MiB; before, they ran on indefinitely."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from tests.support.servers import start_labelling_server, start_server, wait_ready

EXIT_WITHIN_S = 5.0


def _group_members(pgid: int) -> dict[int, str]:
    """Live (not zombie) processes of the group ``pgid``: pid -> command name."""
    members = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:  # exited meanwhile
            continue
        name, rest = stat[stat.index("(") + 1 : stat.rindex(")")], stat[stat.rindex(")") + 2 :].split()
        state, group = rest[0], int(rest[2])
        if group == pgid and state != "Z":
            members[int(entry)] = name
    return members


@pytest.mark.parametrize("server", ["oracle", "labelling"])
def test_kill_9_of_a_server_takes_its_workers_with_it(server: str, tiny_expert_dir: Path, tmp_path: Path) -> None:
    start = start_server if server == "oracle" else start_labelling_server
    running = start(tmp_path, f"orphan-{server}", expert_dir=tiny_expert_dir, args=("--workers", "2"))
    try:
        wait_ready(running)
        pgid = running.process.pid  # spawned in its own group
        helpers = set(_group_members(pgid)) - {pgid}
        assert len(helpers) >= 2, f"expected the workers beside the main process: {_group_members(pgid)}"
        running.process.send_signal(signal.SIGKILL)
        running.process.wait(timeout=10)
        deadline = time.monotonic() + EXIT_WITHIN_S
        while _group_members(pgid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _group_members(pgid), f"left running {EXIT_WITHIN_S} s after kill -9: {_group_members(pgid)}"
    finally:
        for pid in _group_members(running.process.pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize(
    ("server", "sig", "stage"),
    [
        ("oracle", signal.SIGTERM, "calibrating the rating bins"),
        ("oracle", signal.SIGINT, "simulation workers with"),
        ("labelling", signal.SIGTERM, "calibrating the rating bins"),
    ],
    ids=["oracle-sigterm-while-calibrating", "oracle-ctrl-c-while-the-workers-start", "labelling-sigterm"],
)
def test_a_signal_during_startup_stops_the_server_there(
    server: str, sig: signal.Signals, stage: str, tiny_expert_dir: Path, tmp_path: Path
) -> None:
    """A startup never looked at the stop event: an oracle signalled while calibrating went on calibrating
    (minutes on a fresh machine), then started serving, and stopped only then. Its workers, busy with one
    policy's calibration steps each, are not waited for."""
    long_startup = ("--workers", "2", "--calibration-steps", "400000")  # minutes of calibration
    start = start_server if server == "oracle" else start_labelling_server
    running = start(tmp_path, f"startup-{server}-{sig.name}", expert_dir=tiny_expert_dir, args=long_startup)
    pgid = running.process.pid
    try:
        deadline = time.monotonic() + 60
        while stage not in running.log() and time.monotonic() < deadline:
            assert running.process.poll() is None, running.log()
            time.sleep(0.1)
        assert stage in running.log(), running.log()
        time.sleep(1.0)  # well inside the stage
        signalled = time.monotonic()
        running.process.send_signal(sig)
        assert running.process.wait(timeout=30) == 0, running.log()
        assert time.monotonic() - signalled < 10, f"it stopped only after its startup:\n{running.log()}"
        assert f"-server stopped by {sig.name} while starting" in running.log()
        assert "ready in" not in running.log()
        deadline = time.monotonic() + EXIT_WITHIN_S
        while _group_members(pgid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _group_members(pgid), f"left running after the stop: {_group_members(pgid)}"
    finally:
        for pid in _group_members(pgid):
            os.kill(pid, signal.SIGKILL)
        if running.process.poll() is None:
            running.process.kill()
