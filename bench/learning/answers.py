"""What a run's teacher answered, over training: the share of "equal" pairs, per type and phase.

Reads a run directory's ``feedback.sqlite`` (read-only: a running cell can be looked at) and prints,
for each pairwise type (comparisons, descriptive preferences), the answered items in order of
asking, cut into ``--bins`` phases: how many, the share the teacher called "equal", and for
comparisons the median true-return difference of the two segments (their recordings). A teacher
that calls most of an early agent's pairs "equal" gives its reward model nothing to rank by.

Run:  python -m bench.learning.answers runs/grid/HalfCheetah-v5/comparison/seed1
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PAIRWISE = ("comparison", "descriptive_preference")


def pairwise_answers(store: Path, feedback_type: str) -> list[tuple[str, float | None]]:
    """``(preference, |true-return difference| or None)`` of each answered, unskipped item of
    ``feedback_type``, in the order the queries were asked."""
    connection = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
    try:
        rows = connection.execute(
            """SELECT l.preference, a.true_return, b.true_return
               FROM labels l JOIN queries q ON q.query_id = l.query_id
               LEFT JOIN recordings a ON a.query_id = l.query_id AND a.item = l.item AND a.side = 0
               LEFT JOIN recordings b ON b.query_id = l.query_id AND b.item = l.item AND b.side = 1
               WHERE l.feedback_type = ? AND l.skipped = 0 AND l.preference IS NOT NULL
               ORDER BY q.created_at, l.item""",
            (feedback_type,),
        ).fetchall()
    finally:
        connection.close()
    return [(p, abs(a - b) if a is not None and b is not None else None) for p, a, b in rows]


def phases(answers: Sequence[tuple[str, float | None]], bins: int) -> list[dict[str, float | int | None]]:
    """The answers cut into ``bins`` consecutive phases of (nearly) equal size."""
    out: list[dict[str, float | int | None]] = []
    for chunk in np.array_split(np.arange(len(answers)), min(bins, len(answers))):
        picked = [answers[i] for i in chunk]
        gaps = [g for _, g in picked if g is not None]
        out.append({
            "first": int(chunk[0]) + 1, "last": int(chunk[-1]) + 1,
            "equal": sum(p == "equal" for p, _ in picked) / len(picked),
            "median_gap": float(np.median(gaps)) if gaps else None,
        })  # fmt: skip
    return out


def report(run_dir: Path, bins: int) -> str:
    store = run_dir / "feedback.sqlite"
    if not store.is_file():
        raise FileNotFoundError(f"no feedback.sqlite in {run_dir} (a true-reward run asks nothing)")
    lines = [f"# Answers of `{run_dir}`", ""]
    for feedback_type in PAIRWISE:
        answers = pairwise_answers(store, feedback_type)
        if not answers:
            continue
        share = sum(p == "equal" for p, _ in answers) / len(answers)
        lines += [f"{feedback_type}: {len(answers)} answered, {share:.0%} equal", "",
                  "| items | equal | median true-return gap |", "|---|---|---|"]  # fmt: skip
        for phase in phases(answers, bins):
            gap = phase["median_gap"]
            lines.append(f"| {phase['first']}-{phase['last']} | {phase['equal']:.0%} | "
                         f"{'-' if gap is None else f'{gap:.1f}'} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.answers", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--bins", type=int, default=6, help="phases of the run, in order of asking")
    args = p.parse_args(argv)
    try:
        print(report(args.run_dir, max(1, args.bins)))
    except FileNotFoundError as error:
        print(f"answers: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
