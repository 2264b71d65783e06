"""The same two benchmarks on two commits, interleaved in one sitting: did a change slow anything down?

Issue 16 asked that the redesign (commit 803572a) show no slowdown beyond noise in
``bench/oracle_latency.py`` and the learner demo, before and after, in the same run. This driver
checks the older commit out into a temporary git worktree, then runs, round by round, both
benchmarks on each side in alternating order (before, after; then after, before), each side's own
code (its own ``PYTHONPATH`` and working directory) with this interpreter. Alternating cancels a
machine that drifts; the spread between a side's rounds is the noise the difference is judged by.

Run:  python -m bench.before_after --before 803572a~1 --rounds 2 --demo-timesteps 20000
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "bench" / "results" / "before_after.md"
_STEPS_PER_S = re.compile(r"on the (learned|true) reward: [\d,]+ steps in \d+ s \(([\d,]+) steps/s\)")
LATENCY_TYPES = ("rating", "comparison", "demonstration", "correction", "description", "descriptive_preference")


@dataclass
class Side:
    """One commit's measurements over the rounds."""

    name: str
    tree: Path
    latency_p50_ms: dict[str, list[float]] = field(default_factory=dict)
    throughput: dict[str, list[float]] = field(default_factory=dict)
    demo_steps_per_s: dict[str, list[float]] = field(default_factory=dict)
    demo_wall_s: list[float] = field(default_factory=list)


def run_in(tree: Path, args: list[str], log: Path) -> float:
    """Run ``python <args>`` with ``tree``'s own code; its output goes to ``log``. Returns the wall time."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    started = time.perf_counter()
    with log.open("w") as out:
        done = subprocess.run([sys.executable, *args], cwd=tree, env=env, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed in {tree} (exit {done.returncode}); its output: {log}")
    return time.perf_counter() - started


def measure_latency(side: Side, scratch: Path, round_no: int, queries: int, seconds: float) -> None:
    out = scratch / f"latency_{side.name}_{round_no}.json"
    run_in(side.tree, ["bench/oracle_latency.py", "--queries", str(queries), "--seconds", str(seconds),
                       "--out", str(out)], scratch / f"latency_{side.name}_{round_no}.log")  # fmt: skip
    result = json.loads(out.read_text())
    for feedback_type in LATENCY_TYPES:
        p50 = result["types"][feedback_type]["zenoh"]["p50_us"] / 1000
        side.latency_p50_ms.setdefault(feedback_type, []).append(p50)
    for name, value in throughput_figures(result).items():
        side.throughput.setdefault(name, []).append(value)


def throughput_figures(result: dict) -> dict[str, float]:
    """Queries/s of the throughput runs, whatever the result file names them."""
    figures: dict[str, float] = {}
    for key, value in result.get("throughput", {}).items():
        if isinstance(value, dict) and "queries_per_s" in value:
            figures[f"{key} clients"] = float(value["queries_per_s"])
        elif isinstance(value, int | float):
            figures[key] = float(value)
    return figures


def measure_demo(side: Side, scratch: Path, round_no: int, timesteps: int, budget: int) -> None:
    log = scratch / f"demo_{side.name}_{round_no}.log"
    run_dir = scratch / f"demo_{side.name}_{round_no}"
    wall = run_in(side.tree, ["-m", "learner_client.demo", "--timesteps", str(timesteps), "--budget", str(budget),
                              "--run-dir", str(run_dir)], log)  # fmt: skip
    side.demo_wall_s.append(wall)
    for reward, speed in _STEPS_PER_S.findall(log.read_text()):
        side.demo_steps_per_s.setdefault(reward, []).append(float(speed.replace(",", "")))


def spread(values: list[float]) -> str:
    if not values:
        return "n/a"
    mean = statistics.fmean(values)
    return f"{mean:,.1f} ({', '.join(f'{v:,.1f}' for v in values)})"


def ratio(after: list[float], before: list[float]) -> str:
    return f"{statistics.fmean(after) / statistics.fmean(before):.2f}" if after and before else "n/a"


def report(before: Side, after: Side, command: str, before_ref: str, after_ref: str) -> str:
    lines = [
        f"# Before and after: {before_ref} against {after_ref}",
        "",
        f"`{command}` (one sitting, rounds alternate the order; each cell: mean (each round)).",
        "",
        "## Oracle latency over Zenoh, p50 ms per query (`bench/oracle_latency.py`)",
        "",
        "| type | before | after | after / before |",
        "|---|---|---|---|",
    ]
    for t in LATENCY_TYPES:
        b, a = before.latency_p50_ms.get(t, []), after.latency_p50_ms.get(t, [])
        lines.append(f"| {t} | {spread(b)} | {spread(a)} | {ratio(a, b)} |")
    lines += ["", "## Oracle throughput, rating queries/s", "", "| run | before | after | after / before |",
              "|---|---|---|---|"]  # fmt: skip
    for name in sorted(set(before.throughput) | set(after.throughput)):
        b, a = before.throughput.get(name, []), after.throughput.get(name, [])
        lines.append(f"| {name} | {spread(b)} | {spread(a)} | {ratio(a, b)} |")
    lines += ["", "## Learner demo (`learner-demo`), env steps/s", "", "| run | before | after | after / before |",
              "|---|---|---|---|"]  # fmt: skip
    for reward in ("learned", "true"):
        b, a = before.demo_steps_per_s.get(reward, []), after.demo_steps_per_s.get(reward, [])
        lines.append(f"| {reward} reward | {spread(b)} | {spread(a)} | {ratio(a, b)} |")
    lines.append(f"| whole demo, wall s | {spread(before.demo_wall_s)} | {spread(after.demo_wall_s)} | "
                 f"{ratio(after.demo_wall_s, before.demo_wall_s)} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="the older commit (anything git rev-parse takes)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--queries", type=int, default=100, help="oracle_latency.py's measured queries per type")
    parser.add_argument("--seconds", type=float, default=8.0, help="oracle_latency.py's throughput run length")
    parser.add_argument("--demo-timesteps", type=int, default=20_000)
    parser.add_argument("--demo-budget", type=int, default=100)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    before_ref = subprocess.check_output(["git", "rev-parse", "--short", args.before], cwd=ROOT, text=True).strip()
    after_ref = subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True).strip()
    with tempfile.TemporaryDirectory(prefix="before_after_") as tmp:
        scratch = Path(tmp)
        worktree = scratch / "before"
        subprocess.run(["git", "worktree", "add", "--detach", str(worktree), before_ref], cwd=ROOT, check=True,
                       capture_output=True)  # fmt: skip
        try:
            before, after = Side("before", worktree), Side("after", ROOT)
            for round_no in range(args.rounds):
                for side in (before, after) if round_no % 2 == 0 else (after, before):
                    print(f"round {round_no + 1}: {side.name}", flush=True)
                    measure_latency(side, scratch, round_no, args.queries, args.seconds)
                    measure_demo(side, scratch, round_no, args.demo_timesteps, args.demo_budget)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=ROOT, check=False)
    command = "python -m bench.before_after " + " ".join(argv if argv is not None else sys.argv[1:])
    text = report(before, after, command, before_ref, after_ref)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
