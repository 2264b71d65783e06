"""The scoring bench: its paths agree with each other (it asserts so before timing), and it writes every figure."""

from __future__ import annotations

import re
from pathlib import Path

from bench.scoring import BATCHES, main


def test_the_scoring_bench_times_every_path_and_writes_its_table(tmp_path: Path) -> None:
    results = tmp_path / "scoring.md"
    assert main(["--rounds", "1", "--seconds", "0.01", "--results", str(results), "--note", "a test run"]) == 0
    text = results.read_text()
    rows = [line for line in text.splitlines() if re.match(r"\| \d+ \|", line)]
    assert [int(line.split("|")[1]) for line in rows] == list(BATCHES)
    assert all(len(line.split("|")) == 10 for line in rows)  # eight figures a row
    assert re.search(r"\d+\.\d+x torch's, \d+\.\d+x `ndarray.mean`'s", text)
    rollout = r"in torch\): (\d+\.\d+) ms of the models' work per step, bookkeeping left out, (\d+\.\d+)x"
    match = re.search(rollout, text)
    assert match and float(match.group(1)) > 0 and float(match.group(2)) > 0
    assert text.rstrip().endswith("a test run")
