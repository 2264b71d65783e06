"""``learner-client`` as a separate process with small settings, for the integration tests; and a
look at the processes it leaves (``/proc``: every descendant of a learner, alive or not)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.support import TEST_ENV

SMALL_LEARNER = (
    "--n-envs", "2",
    "--segment-length", "20",
    "--items-per-query", "4",
    "--type-choice", "round_robin",
    "--reward-hidden", "32,32",
    "--reward-round-seconds", "2",
    "--checkpoint-every", "2000",
    "--no-progress",
)  # fmt: skip


def learner_command(run_dir: Path, *args: str) -> list[str]:
    """The ``learner-client`` command line of a small run of ``TEST_ENV`` in ``run_dir``."""
    return [sys.executable, "-m", "learner_client.cli", "--env", TEST_ENV, "--run-dir", str(run_dir), *SMALL_LEARNER,
            *args]  # fmt: skip


def run_learner(run_dir: Path, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        learner_command(run_dir, *args),
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=run_dir.parent,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert result.returncode == 0, f"learner-client exited with {result.returncode}:\n{result.stdout}\n{result.stderr}"
    return result


def start_learner(run_dir: Path, *args: str) -> subprocess.Popen[bytes]:
    """Start ``learner_command`` in a process group of its own (so a test can signal the group, as
    a terminal's Ctrl-C does, and kill what is left), its stdout and stderr in ``output_of``'s files."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    stdout, stderr = output_of(run_dir)
    with stdout.open("wb") as out, stderr.open("wb") as err:
        return subprocess.Popen(learner_command(run_dir, *args), stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                cwd=run_dir.parent, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip


def output_of(run_dir: Path) -> tuple[Path, Path]:
    """Where ``start_learner`` writes the stdout and the stderr of the run in ``run_dir``."""
    return run_dir.parent / f"{run_dir.name}.stdout", run_dir.parent / f"{run_dir.name}.stderr"


def kill_group(process: subprocess.Popen[bytes]) -> None:
    """SIGKILL the group ``start_learner`` made (a test's cleanup: whatever is left of it)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(process.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(10)


def descendants(pid: int) -> set[int]:
    """Every living process under ``pid``: its children, theirs, and so on (read from ``/proc``)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (parent := _parent_of(int(entry.name))) is not None:
            children.setdefault(parent, []).append(int(entry.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found and alive(child):
                found.add(child)
                todo.append(child)
    return found


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by whoever adopted it, does not)."""
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def catches(pid: int, sig: signal.Signals) -> bool:
    """Whether ``pid`` has a handler installed for ``sig`` (``SigCgt`` in ``/proc/<pid>/status``)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = next((line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), "0")
    return bool(int(caught, 16) >> (sig - 1) & 1)


def wait_gone(pids: set[int], timeout_s: float) -> set[int]:
    """Wait until none of ``pids`` runs, at most ``timeout_s``; return those still running."""
    deadline = time.monotonic() + timeout_s
    while (left := {pid for pid in pids if alive(pid)}) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def _parent_of(pid: int) -> int | None:
    stat = _stat(pid)
    return int(stat[1]) if stat is not None else None


def _stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name: state, parent id, ... (None: gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()  # the name, in parentheses, may hold spaces and ")"
