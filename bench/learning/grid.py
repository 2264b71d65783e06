"""A learning benchmark that survives interruptions: environments x reward configs x seeds.

Every cell is one public ``learner-client`` run (against a fresh ``oracle-server`` of its own for
the learned configs, so no cell's answers depend on what another asked), then ``learner-client
evaluate`` of its final policy. A finished cell is appended, as one JSON line, to the results file
(``bench/results/learning/cells.jsonl`` by default), which is what gets committed. Run the same
command again after an interruption: cells already in the results file are skipped, a cell whose
run directory holds a checkpoint resumes from it (the learner reloads its agent, its answered
feedback and its reward models; the oracle its persisted state), and a cell that finished but was
not yet recorded is only evaluated and recorded.

Run:  python -m bench.learning.grid --envs HalfCheetah-v5 --configs true,mix --seeds 0,1,2 \\
          --timesteps 500000 --budget 1500 --parallel 2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.calibration_cache import keep_calibration, seed_calibration
from bench.learning.configs import CONFIGS, PEER, config_args, is_learned, needs_oracle, oracle_args
from bench.learning.curves import downsampled_progress

DEFAULT_RESULTS = Path(__file__).resolve().parents[1] / "results" / "learning" / "cells.jsonl"
ORACLE_READY_S = 300.0
STOP_GRACE_S = 30.0
SIGNAL_POLL_S = 0.5
"""How often the main thread wakes while cells run. Python runs signal handlers in the main thread
only, and a SIGTERM that the kernel hands to another thread (an oracle's Zenoh session's, say) wakes
no blocked wait: the driver once went on starting learners 40 s after it."""


@dataclass(frozen=True)
class Cell:
    """One (environment, reward config, seed) of the grid."""

    env_id: str
    config: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.env_id}/{self.config}/seed{self.seed}"


@dataclass(frozen=True)
class GridSettings:
    timesteps: int
    budget: int
    runs_dir: Path
    results: Path
    parallel: int
    evaluation_episodes: int
    checkpoint_every: int
    extra_args: tuple[str, ...] = ()
    """Further ``learner-client`` options of every cell."""
    oracle_args: tuple[str, ...] = ()
    """Further ``oracle-server`` options (e.g. ``--beta 0.1``)."""
    sitting: str = ""
    """Which invocation of the driver ran the cell (its start time and pid): the cells of one sitting
    shared the machine's conditions, side by side or one after the other, so the report compares
    their speeds only within a sitting."""


def finished_keys(results: Path) -> set[str]:
    """Keys of the cells the results file already holds (a torn last line, from a kill while
    appending, is ignored and its cell run again)."""
    if not results.is_file():
        return set()
    keys = set()
    for line in results.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            keys.add(json.loads(line)["key"])
    return keys


_append_lock = threading.Lock()


def append_result(results: Path, record: dict[str, object]) -> None:
    """One line per cell, written and flushed under a lock (two cells may finish together)."""
    results.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(record, sort_keys=True) + "\n"
    with _append_lock, results.open("a") as out:
        if out.tell() and not _ends_with_newline(results):
            out.write("\n")  # a torn line from a killed run: never glue a record onto it
        out.write(line)
        out.flush()
        os.fsync(out.fileno())


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


# -- child processes -------------------------------------------------------------------------------

_children: set[subprocess.Popen[bytes]] = set()
_children_lock = threading.Lock()
_stopping = threading.Event()


def _spawn(command: Sequence[str], log: Path) -> subprocess.Popen[bytes]:
    """Start ``command`` in a process group of its own (so its own children can be stopped with it),
    stopped by the kernel if this driver dies first; remembered, so that a signal stops them all.

    Raises:
        CellFailed: the driver was stopped (the process, started as the signal came, is stopped again).
    """
    from network.processes import spawn

    process = spawn(command, log_path=log)
    with _children_lock:
        _children.add(process)
        stopping = _stopping.is_set()  # set before the signal's handler took the lock: it may have missed this one
    if stopping:
        _stop(process, grace_s=10.0)
        raise CellFailed(f"interrupted before the {log.stem} of {log.parent} began")
    return process


def _stop(process: subprocess.Popen[bytes], grace_s: float = STOP_GRACE_S) -> None:
    """Stop a cell's process as every server is stopped (``network.processes.stop``: SIGTERM, then
    its group killed if it or its children outlive ``grace_s``); never raises."""
    from network import processes

    with _children_lock:
        _children.discard(process)
    with contextlib.suppress(processes.ServerDidNotStop):
        processes.stop(process, grace_s)


def stop_all_children() -> None:
    """Stop every child at once: an oracle still starting up takes its whole grace to go, and one
    after the other two of them kept a stopped driver waiting 20 s."""
    with _children_lock:
        children = list(_children)
    stoppers = [threading.Thread(target=_stop, args=(child, 10.0)) for child in children]
    for stopper in stoppers:
        stopper.start()
    for stopper in stoppers:
        stopper.join()


@contextlib.contextmanager
def oracle_for(cell: Cell, run_dir: Path, settings: GridSettings) -> Iterator[str | None]:
    """A fresh oracle for a learned cell, its state persisted in the cell's run directory (a resumed
    cell gets the same rating window and clusters back); None for the true-reward baseline."""
    if not needs_oracle(cell.config):
        yield None
        return
    from network.processes import ServerExited, oracle_command, wait_until_answering
    from network.zenoh_config import free_port

    port = free_port()
    state_dir = run_dir / "oracle_state"
    cache = settings.runs_dir / "calibration_cache"
    seed_calibration(cache, state_dir, cell.env_id)
    command = oracle_command(
        cell.env_id, port=port, answerer_id=f"grid-{cell.seed}", expert_dir=_shipped_expert_dir(), state_dir=state_dir,
        extra=["--teacher-seed", str(cell.seed), *oracle_args(cell.config), *settings.oracle_args],
    )  # fmt: skip
    server = _spawn(command, run_dir / "oracle.log")
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        try:
            wait_until_answering(endpoint, cell.env_id, process=server, timeout_s=ORACLE_READY_S)
        except (ServerExited, TimeoutError) as error:  # one cell's oracle fails, not the grid
            if _stopping.is_set():
                raise CellFailed(f"{cell.key}: interrupted") from error
            raise CellFailed(f"{cell.key}: its oracle never answered ({error}); see {run_dir}/oracle.log") from error
        keep_calibration(cache, state_dir, cell.env_id)
        yield endpoint
    finally:
        _stop(server)


def _shipped_expert_dir() -> Path:
    from experts.loading import SHIPPED_EXPERT_DIR

    return SHIPPED_EXPERT_DIR


def _learner(*args: str) -> list[str]:
    return [sys.executable, "-m", "learner_client.cli", *args]


IMITATION = "imitation==1.0.1"


def _peer(settings: GridSettings) -> list[str]:
    """The peer's command: imitation installed beside this project's pins (``peer.py`` says why)."""
    target = settings.runs_dir / "imitation"
    if not (target / "imitation").is_dir():
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), IMITATION],
                       check=True)  # fmt: skip
    return ["env", f"PYTHONPATH={target.resolve()}", sys.executable, "-m", "bench.learning.peer"]


def _run(command: Sequence[str], log: Path) -> int:
    process = _spawn(command, log)
    try:
        return process.wait()
    finally:
        _stop(process)


# -- one cell ----------------------------------------------------------------------------------------


class CellFailed(RuntimeError):
    """A cell's learner or evaluation exited with an error (its log says why)."""


def run_dir_of(cell: Cell, settings: GridSettings) -> Path:
    return settings.runs_dir / cell.env_id / cell.config / f"seed{cell.seed}"


def next_step(cell: Cell, settings: GridSettings, recorded: set[str]) -> str:
    """What the driver does with ``cell`` next: ``recorded`` (skipped; a second run of it is recorded as
    ``<key>/run2``), ``evaluate`` (trained, not recorded), ``resume`` (a checkpoint in its run directory) or
    ``run``."""
    if cell.key in recorded:
        return "recorded"
    run_dir = run_dir_of(cell, settings)
    if _finished(run_dir / "summary.json", settings.timesteps):
        return "evaluate"
    return "resume" if (run_dir / "agent.zip").is_file() else "run"


def print_plan(cells: Sequence[Cell], settings: GridSettings) -> None:
    """One line per cell: what the driver would do with it, and the runs of it the results file holds."""
    recorded = finished_keys(settings.results)
    todo = 0
    for cell in cells:
        runs = sum(1 for key in recorded if key == cell.key or key.startswith(f"{cell.key}/run"))
        step = next_step(cell, settings, recorded)
        todo += step != "recorded"
        where = f" from {run_dir_of(cell, settings)}" if step in ("evaluate", "resume") else ""
        print(f"{step:<9} {cell.key}{where}" + (f" ({runs} runs)" if runs > 1 else ""))
    print(f"{len(cells) - todo} of {len(cells)} cells recorded in {settings.results}; {todo} to run")


def run_cell(cell: Cell, settings: GridSettings) -> dict[str, object]:
    """Train (or resume, or only evaluate) one cell and return its record."""
    run_dir = run_dir_of(cell, settings)
    summary_file = run_dir / "summary.json"
    resumed = (run_dir / "agent.zip").is_file()
    if not _finished(summary_file, settings.timesteps):
        summary_file.unlink(missing_ok=True)
        with oracle_for(cell, run_dir, settings) as endpoint:
            trainer = _peer(settings) if cell.config == PEER else _learner()
            command = [
                *trainer, "--env", cell.env_id, "--seed", str(cell.seed), "--timesteps", str(settings.timesteps),
                "--budget", str(settings.budget), "--run-dir", str(run_dir), "--no-progress",
                "--checkpoint-every", str(settings.checkpoint_every),
                *(["--connect", endpoint] if endpoint else []), *config_args(cell.config), *settings.extra_args,
            ]  # fmt: skip
            started = time.monotonic()
            code = _run(command, run_dir / "learner.log")
            _add_wall(run_dir, time.monotonic() - started)
            if _stopping.is_set():
                raise CellFailed(f"{cell.key}: interrupted")
            if code != 0 or not summary_file.is_file():
                raise CellFailed(f"{cell.key}: learner-client exited {code}; see {run_dir / 'learner.log'}")
            if not _finished(summary_file, settings.timesteps):
                raise CellFailed(f"{cell.key}: stopped before {settings.timesteps:,} steps (resumes next time)")
    episodes = str(settings.evaluation_episodes)
    if _run(_learner("evaluate", "--run-dir", str(run_dir), "--episodes", episodes), run_dir / "evaluate.log"):
        raise CellFailed(f"{cell.key}: evaluation failed; see {run_dir / 'evaluate.log'}")
    return _record(cell, settings, run_dir, resumed)


def _finished(summary_file: Path, timesteps: int) -> bool:
    if not summary_file.is_file():
        return False
    with contextlib.suppress(json.JSONDecodeError, KeyError):
        return int(json.loads(summary_file.read_text())["timesteps"]) >= timesteps
    return False


def _add_wall(run_dir: Path, seconds: float) -> None:
    """Wall time over all attempts of a cell (a resumed cell's summary only knows its last one)."""
    path = run_dir / "attempts.json"
    attempts = json.loads(path.read_text()) if path.is_file() else []
    attempts.append(seconds)
    path.write_text(json.dumps(attempts))


def code_commit() -> str | None:
    """The commit of the code that ran (None outside a git checkout), so a record says which
    version of the learner it measured; "+changes" marks a working tree with local edits."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True)  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def _cpu_seconds(summary: dict[str, Any]) -> dict[str, float]:
    """CPU seconds of the last attempt: the agent's process, the feedback process, and of it reward
    training and query planning (learners before 2026-12-18 did not count them)."""
    names = ("agent", "feedback", "training", "planning")
    return {name: summary[f"{name}_cpu_s"] for name in names if f"{name}_cpu_s" in summary}


def _record(cell: Cell, settings: GridSettings, run_dir: Path, resumed: bool) -> dict[str, object]:
    summary = json.loads((run_dir / "summary.json").read_text())
    evaluation = json.loads((run_dir / "evaluation.json").read_text())
    attempts_file = run_dir / "attempts.json"
    attempts = json.loads(attempts_file.read_text()) if attempts_file.is_file() else []
    return {
        "key": cell.key,
        "env": cell.env_id,
        "config": cell.config,
        "seed": cell.seed,
        "args": config_args(cell.config) + list(settings.extra_args),
        "oracle_args": oracle_args(cell.config) + list(settings.oracle_args) if needs_oracle(cell.config) else [],
        "timesteps": summary["timesteps"],
        "budget": settings.budget if is_learned(cell.config) else 0,
        "eval_return_mean": evaluation["mean"],
        "eval_return_std": evaluation["std"],
        "eval_returns": evaluation["returns"],
        "eval_deterministic": evaluation["deterministic"],
        "train_final_return": summary["final_return"],
        "steps_per_s": summary["steps_per_s"],
        "wall_s": sum(attempts) if attempts else summary["wall_s"],
        "attempts": len(attempts),
        "resumed": resumed or len(attempts) > 1,
        "parallel": settings.parallel,
        "sitting": settings.sitting,
        "commit": code_commit(),
        "feedback": summary["feedback"],
        "asked_items": summary["asked_items"],
        "cpu_s": _cpu_seconds(summary),
        "reward_correlation": summary["reward_correlation"],
        "curve": downsampled_progress(run_dir / "logs"),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


# -- the grid ----------------------------------------------------------------------------------------


def run_grid(cells: Sequence[Cell], settings: GridSettings) -> int:
    """Run the cells not yet in the results file, ``settings.parallel`` at a time; return how many
    failed (each is retried by the next invocation)."""
    done = finished_keys(settings.results)
    todo = [c for c in cells if c.key not in done]
    print(f"{len(cells) - len(todo)} of {len(cells)} cells already recorded in {settings.results}; {len(todo)} to run")
    failures = 0

    def one(cell: Cell) -> None:
        nonlocal failures
        if _stopping.is_set():
            return
        started = time.monotonic()
        print(f"[start] {cell.key}", flush=True)
        try:
            record = run_cell(cell, settings)
        except CellFailed as error:
            failures += 1
            print(f"[failed] {error}", flush=True)
            return
        append_result(settings.results, record)
        print(f"[done] {cell.key}: eval return {record['eval_return_mean']:.1f}, "
              f"{record['steps_per_s']:.0f} steps/s, {time.monotonic() - started:.0f} s", flush=True)  # fmt: skip

    with ThreadPoolExecutor(max_workers=settings.parallel) as pool:
        pending = {pool.submit(one, cell) for cell in todo}
        while pending:  # never one blocking wait: a signal's handler runs only when this thread wakes
            done_now, pending = wait(pending, timeout=SIGNAL_POLL_S)
            for future in done_now:
                future.result()
    return failures


def _on_signal(signum: int, _frame: object) -> None:
    _stopping.set()
    stop_all_children()
    raise SystemExit(128 + signum)


def parse_cells(text: str) -> list[Cell]:
    """``ENV/CONFIG/seedN,...`` (the keys of the results file) as cells.

    Raises:
        ValueError: a key not of that form.
    """
    cells = []
    for key in (k.strip() for k in text.split(",") if k.strip()):
        parts = key.split("/")
        if len(parts) != 3 or not parts[2].startswith("seed") or not parts[2][4:].isdigit():
            raise ValueError(f"cell {key!r} is not ENV/CONFIG/seedN (e.g. Walker2d-v5/mix+noclip/seed0)")
        cells.append(Cell(parts[0], parts[1], int(parts[2][4:])))
    return cells


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.learning.grid", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--envs", default="HalfCheetah-v5,Walker2d-v5", help="comma-separated environment ids")
    p.add_argument("--configs", default="true,mix", help=f"comma-separated, each one of {sorted(CONFIGS)} or "
                   f"{PEER}, optionally with +modifiers (e.g. mix+shift0)")  # fmt: skip
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--cells", default="", help="comma-separated cell keys ENV/CONFIG/seedN, run in this order "
                   "instead of --envs x --configs x --seeds (e.g. two unrelated cells side by side)")  # fmt: skip
    p.add_argument("--timesteps", type=int, default=500_000)
    p.add_argument("--budget", type=int, default=1500, help="feedback items per learned cell")
    p.add_argument("--parallel", type=int, default=1, help="cells side by side (2 fit two cores)")
    p.add_argument("--runs-dir", type=Path, default=Path("runs/learning"))
    p.add_argument("--results", type=Path, default=DEFAULT_RESULTS, help="JSON lines, one per finished cell")
    p.add_argument("--episodes", type=int, default=10, help="deterministic evaluation episodes of the final policy")
    p.add_argument("--checkpoint-every", type=int, default=25_000, help="steps between checkpoints to resume from")
    p.add_argument("--learner-args", default="", help="further learner-client options for every cell")
    p.add_argument("--oracle-args", default="", help="further oracle-server options, e.g. '--beta 0.1'")
    p.add_argument("--dry-run", action="store_true", help="print what would be done with each cell (recorded, "
                   "evaluate, resume or run) against --results and --runs-dir, and start nothing")  # fmt: skip
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cells = parse_cells(args.cells) if args.cells else [
            Cell(env, config.strip(), int(seed))
            for env in args.envs.split(",")
            for config in args.configs.split(",") if config.strip()
            for seed in args.seeds.split(",")
        ]  # fmt: skip
        for cell in cells:
            config_args(cell.config)
    except (KeyError, ValueError) as error:
        print(f"grid: {error.args[0]}", file=sys.stderr)
        return 2
    settings = GridSettings(
        timesteps=args.timesteps, budget=args.budget, runs_dir=args.runs_dir, results=args.results,
        parallel=max(1, args.parallel), evaluation_episodes=args.episodes, checkpoint_every=args.checkpoint_every,
        extra_args=tuple(args.learner_args.split()), oracle_args=tuple(args.oracle_args.split()),
        sitting=f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')}/{os.getpid()}",
    )  # fmt: skip
    if args.dry_run:
        print_plan(cells, settings)
        return 0
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    try:
        failures = run_grid(cells, settings)
    finally:
        stop_all_children()
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
