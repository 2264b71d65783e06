"""Where a run's budget went, and why: its type choices per phase, from ``logs/choices.csv``.

Reads a run directory's ``logs/choices.csv`` (a running cell can be looked at) and prints, for each of
``--bins`` phases of the run's steps, the items asked per type and, per type, the mean of what the
chooser weighed: its uncertainty, its weight (gate, yield and progress over cost) and its progress
factor where measured (``--type-progress``). A type that keeps the budget while its uncertainty does
not fall is a sink (diagnosis.md, H9h).

Run:  python -m bench.learning.choices runs/grid/Walker2d-v5/mix/seed1 --bins 5
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

MEASURES = ("uncertainty", "weight", "progress")


@dataclass
class Phase:
    """One phase's choices: steps ``[first, last]``, items asked per type and the chooser's measures
    per type (lists of the finite values logged)."""

    first: int
    last: int
    items: dict[str, int] = field(default_factory=dict)
    measures: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def mean(self, measure: str, feedback_type: str) -> float | None:
        values = self.measures.get(measure, {}).get(feedback_type, [])
        return sum(values) / len(values) if values else None


def read_choices(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The run's types (in the file's column order) and its rows, oldest first.

    Raises:
        FileNotFoundError: no such file (a true-reward run chooses nothing).
        ValueError: the file has no ``step`` and ``chosen`` columns.
    """
    if not path.is_file():
        raise FileNotFoundError(f"no {path} (a true-reward run asks nothing)")
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        columns = reader.fieldnames or []
        if not {"step", "chosen", "items"} <= set(columns):
            raise ValueError(f"{path} is not a choices log: its columns are {columns}")
        rows = list(reader)
    types = [c.removeprefix("uncertainty_") for c in columns if c.startswith("uncertainty_")]
    return types, rows


def phases(types: Sequence[str], rows: Sequence[dict[str, str]], bins: int) -> list[Phase]:
    """The rows cut into ``bins`` phases of equal step ranges (from step 0 to the last choice's)."""
    if not rows:
        return []
    end = max(int(r["step"]) for r in rows) + 1
    width = math.ceil(end / bins)
    out = [Phase(i * width, min((i + 1) * width, end) - 1) for i in range(bins) if i * width < end]
    for phase in out:
        phase.items = dict.fromkeys(types, 0)
        phase.measures = {m: {t: [] for t in types} for m in MEASURES}
    for row in rows:
        phase = out[int(row["step"]) // width]
        phase.items[row["chosen"]] = phase.items.get(row["chosen"], 0) + int(row["items"])
        for measure in MEASURES:
            for t in types:
                value = row.get(f"{measure}_{t}", "")
                if value and math.isfinite(float(value)):
                    phase.measures[measure][t].append(float(value))
    return out


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def report(run_dir: Path, bins: int) -> str:
    types, rows = read_choices(run_dir / "logs" / "choices.csv")
    cut = phases(types, rows, bins)
    total = {t: sum(p.items.get(t, 0) for p in cut) for t in types}
    lines = [f"# Type choices of `{run_dir}`", "",
             f"{len(rows)} queries, {sum(total.values())} items: "
             + ", ".join(f"{t} {n}" for t, n in total.items()), "",
             "Items asked per phase of the run's steps (each type's mean uncertainty / weight / progress in brackets; "
             "- where the chooser logged none):", "",
             "| steps | " + " | ".join(types) + " |", "|---|" + "---|" * len(types)]  # fmt: skip
    for phase in cut:
        cells = [
            f"{phase.items.get(t, 0)} ({' / '.join(_cell(phase.mean(m, t)) for m in MEASURES)})" for t in types
        ]
        lines.append(f"| {phase.first:,}-{phase.last:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.choices", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--bins", type=int, default=5, help="phases of the run, equal ranges of steps")
    args = p.parse_args(argv)
    try:
        print(report(args.run_dir, max(1, args.bins)))
    except (FileNotFoundError, ValueError) as error:
        print(f"choices: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
