"""How a ``learner-client`` process ends, as a real process against a real ``oracle-server``.

SIGTERM or SIGINT, to the learner alone or to its whole process group (as a terminal's Ctrl-C, or a
benchmark driver stopping a cell), while it sets up or while it trains: it exits with 0 within 10 s,
with a checkpoint and its summary, leaves no process behind and no leaked semaphore, and the same
command resumes the run (still importing torch and SB3, it has nothing to save: it exits at once).
A SIGKILL cannot be handled: then its feedback process must follow it.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from network.zenoh_config import free_port
from tests.support.answerers import wait_until
from tests.support.learners import (
    catches,
    descendants,
    kill_group,
    output_of,
    run_learner,
    start_learner,
    wait_gone,
)
from tests.support.servers import ServerProcess

pytestmark = pytest.mark.slow

TIMESTEPS = ("--timesteps", "4096")
"""One PPO rollout of 2 envs x 2048 steps: stopped within it, the resumed run does it again."""
EXIT_S = 10.0
"""From the signal to the learner's exit, at most."""
ORPHAN_S = 5.0
"""From the learner's death to that of the last process it started, at most."""


def logged(run_dir: Path, status: str = "%") -> int:
    """Queries in the run's log so far, of a status (0 before the log exists). The first is asked at
    the agent's first step: from then on the agent trains, and the feedback process serves it."""
    try:
        with sqlite3.connect(f"file:{run_dir / 'feedback.sqlite'}?mode=ro", uri=True, timeout=1.0) as db:
            return int(db.execute("SELECT COUNT(*) FROM queries WHERE status LIKE ?", (status,)).fetchone()[0])
    except sqlite3.Error:
        return 0


def feedback_process_started(pid: int) -> bool:
    """Whether the learner ``pid`` has started its feedback process (a spawned multiprocessing child)."""
    for child in descendants(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                return True
        except OSError:
            continue
    return False


def output(run_dir: Path) -> str:
    stdout, stderr = output_of(run_dir)
    return f"stdout:\n{stdout.read_text(errors='replace')}\nstderr:\n{stderr.read_text(errors='replace')}"


def wait_for(condition: Callable[[], bool], process: subprocess.Popen[bytes], run_dir: Path) -> None:
    """Wait until ``condition``; fail with the learner's output if it exits first."""
    wait_until(lambda: condition() or process.poll() is not None, timeout=180)
    assert process.poll() is None, f"learner-client exited with {process.returncode} early:\n{output(run_dir)}"


@pytest.mark.parametrize(
    ("sig", "when", "to_group"),
    [
        # while the feedback process starts up
        pytest.param(signal.SIGTERM, "setup", False, id="sigterm-in-setup"),
        # a driver stopping the whole group: the feedback process gets it too
        pytest.param(signal.SIGTERM, "training", True, id="sigterm-to-group-in-training"),
        pytest.param(signal.SIGINT, "training", True, id="ctrl-c-in-training"),
    ],
)
def test_a_signal_ends_the_run_in_order_and_the_same_command_resumes_it(
    oracle: ServerProcess, tmp_path: Path, sig: signal.Signals, when: str, to_group: bool
) -> None:
    run_dir = tmp_path / "run"
    args = (*TIMESTEPS, "--budget", "40", "--connect", oracle.endpoint)
    process = start_learner(run_dir, *args)
    try:
        if when == "setup":
            wait_for(lambda: feedback_process_started(process.pid), process, run_dir)  # the agent waits on it
            assert not logged(run_dir)
        else:
            wait_for(lambda: logged(run_dir) > 0, process, run_dir)
        started = descendants(process.pid)  # the feedback process and multiprocessing's resource tracker
        if to_group:
            os.killpg(process.pid, sig)
        else:
            process.send_signal(sig)
        try:
            code = process.wait(EXIT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"learner-client did not exit within {EXIT_S:.0f} s of {sig.name}:\n{output(run_dir)}")
        assert code == 0, output(run_dir)
        assert not wait_gone(started, ORPHAN_S), f"left running after {sig.name}:\n{output(run_dir)}"
    finally:
        kill_group(process)
    stdout, stderr = (path.read_text(errors="replace") for path in output_of(run_dir))
    assert f"stopped by {sig.name}" in stdout, output(run_dir)
    assert "leaked semaphore" not in stderr and "Traceback" not in stderr, output(run_dir)
    for name in ("agent.zip", "normalization.npz", "summary.json"):
        assert (run_dir / name).is_file(), name
    if when == "training":  # the feedback process stopped in order: its last counters made the summary
        assert json.loads((run_dir / "summary.json").read_text())["asked_items"] > 0, output(run_dir)
    resumed = run_learner(run_dir, *args)
    assert "resuming" in resumed.stdout, resumed.stdout
    assert json.loads((run_dir / "summary.json").read_text())["timesteps"] >= 4096
    assert "leaked semaphore" not in resumed.stderr, resumed.stderr


def test_a_signal_while_it_still_imports_ends_it_at_once(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    process = start_learner(run_dir, *TIMESTEPS, "--connect", f"tcp/127.0.0.1:{free_port()}")
    try:
        wait_for(lambda: catches(process.pid, signal.SIGTERM), process, run_dir)  # its handler is in place
        process.send_signal(signal.SIGTERM)
        code = process.wait(EXIT_S)
    finally:
        kill_group(process)
    assert code == 0, output(run_dir)
    stdout, stderr = (path.read_text(errors="replace") for path in output_of(run_dir))
    assert "stopped by SIGTERM" in stdout + stderr and "Traceback" not in stderr, output(run_dir)


def test_a_killed_learner_leaves_no_feedback_process(oracle: ServerProcess, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    # answers keep coming and full-size reward models are sent back: the feedback process is busy
    process = start_learner(run_dir, "--timesteps", "200000", "--budget", "400", "--initial-fraction", "0.5",
                            "--reward-hidden", "128,128,128", "--connect", oracle.endpoint)  # fmt: skip
    try:
        wait_for(lambda: logged(run_dir, "answered") >= 3, process, run_dir)
        started = descendants(process.pid)
        assert started, "no feedback process"
        process.kill()
        process.wait()
        left = wait_gone(started, ORPHAN_S)
        assert not left, f"running {ORPHAN_S:.0f} s after the learner's SIGKILL: {sorted(left)}\n{output(run_dir)}"
    finally:
        kill_group(process)
