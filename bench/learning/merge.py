"""Merge results files of other sittings (another runs-dir, another machine) into one.

A record new to the target is appended as it is. One the target already holds, the same run, is
skipped, so merging twice changes nothing. A record of a cell the target holds from another run
(a second run of a seed, to see the spread between runs of one config) is kept beside it, as
``<key>/run<n>`` with ``"run": n``: the report counts every run of a config in its IQM, and the
driver, which skips recorded keys, still sees the cell's own key as done.

Run:  python -m bench.learning.merge RESULTS... --into bench/results/learning/cells.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.learning.grid import Cell, append_result

OWN_FIELDS = ("key", "run", "note")
"""What a merge may set on a record: left out when telling whether two records are the same run."""


@dataclass
class Merged:
    added: list[str] = field(default_factory=list)
    """Keys appended (a second run's with its ``/run<n>``)."""
    already: list[str] = field(default_factory=list)
    """Keys of records the target held already (the same run)."""

    def describe(self, into: Path) -> str:
        added = ", ".join(self.added) if self.added else "nothing new"
        return f"{into}: added {len(self.added)} ({added}); {len(self.already)} held already"


REQUIRED = ("key", "env", "config", "seed")


def read_records(path: Path) -> Iterator[dict[str, Any]]:
    """The records of a results file, in order (a torn line, from a kill while appending, is skipped).

    Raises:
        ValueError: a whole line that is not a cell's record.
    """
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not isinstance(record, dict) or any(name not in record for name in REQUIRED):
            raise ValueError(f"{path}:{number}: not a grid record (one needs {', '.join(REQUIRED)})")
        yield record


def cell_key(record: dict[str, Any]) -> str:
    """The record's cell (``ENV/CONFIG/seedN``), whichever run of it the record is."""
    return Cell(record["env"], record["config"], int(record["seed"])).key


def _run_itself(record: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in record.items() if k not in OWN_FIELDS}


def merge(sources: Sequence[Path], into: Path, note: str | None = None) -> Merged:
    """Append the records of ``sources`` that ``into`` lacks (see the module's docstring).

    Args:
        note: set as each added record's ``note`` (what it was run as, if not its config's today).

    Raises:
        FileNotFoundError: a source does not exist.
        ValueError: a line of a source or of ``into`` is not a grid record (nothing is appended then).
    """
    held = list(read_records(into)) if into.is_file() else []
    keys = {r["key"] for r in held}
    runs: dict[str, list[dict[str, Any]]] = {}
    for record in held:
        runs.setdefault(cell_key(record), []).append(_run_itself(record))
    for source in sources:
        if not source.is_file():
            raise FileNotFoundError(f"no results file {source}")
    incoming = [record for source in sources for record in read_records(source)]  # all read before one is written
    merged = Merged()
    for record in incoming:
        cell, itself = cell_key(record), _run_itself(record)
        if itself in runs.get(cell, []):
            merged.already.append(record["key"])
            continue
        record = dict(record)
        if cell in keys:
            n = 2
            while f"{cell}/run{n}" in keys:
                n += 1
            record.update(key=f"{cell}/run{n}", run=n)
        if note is not None:
            record["note"] = note
        append_result(into, record)
        keys.add(record["key"])
        runs.setdefault(cell, []).append(itself)
        merged.added.append(record["key"])
    return merged


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.merge", description=__doc__.splitlines()[0])
    p.add_argument("sources", nargs="+", type=Path, help="results files (JSON lines) to merge")
    p.add_argument("--into", type=Path, required=True, help="the results file to append to (created if missing)")
    p.add_argument("--note", default=None, help="set as each added record's note")
    args = p.parse_args(argv)
    try:
        merged = merge(args.sources, args.into, args.note)
    except (FileNotFoundError, ValueError) as error:
        print(f"bench.learning.merge: {error}", file=sys.stderr)
        return 2
    print(merged.describe(args.into))
    return 0


if __name__ == "__main__":
    sys.exit(main())
