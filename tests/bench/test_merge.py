"""Merging results files: new cells appended, the same run never twice, another run of a recorded
cell kept beside it as ``/run<n>`` (which the report counts and the driver still sees as done)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.learning.grid import append_result, finished_keys
from bench.learning.merge import main, merge, read_records
from bench.learning.report import summarise


def record(config: str, seed: int, eval_return: float, sitting: str = "s1") -> dict[str, object]:
    return {
        "key": f"Walker2d-v5/{config}/seed{seed}", "env": "Walker2d-v5", "config": config, "seed": seed,
        "timesteps": 500_000, "eval_return_mean": eval_return, "steps_per_s": 200.0, "sitting": sitting,
        "feedback": {}, "reward_correlation": {}, "parallel": 2, "eval_returns": [eval_return], "resumed": False,
    }  # fmt: skip


def results(path: Path, *records: dict[str, object]) -> Path:
    for r in records:
        append_result(path, r)
    return path


def test_new_cells_are_appended_and_a_second_merge_adds_nothing(tmp_path: Path) -> None:
    into = results(tmp_path / "cells.jsonl", record("true", 0, 1400.0))
    source = results(tmp_path / "new.jsonl", record("true", 0, 1400.0), record("mix", 0, 1600.0))
    first = merge([source], into)
    assert first.added == ["Walker2d-v5/mix/seed0"] and first.already == ["Walker2d-v5/true/seed0"]
    assert merge([source], into).added == []
    assert [r["key"] for r in read_records(into)] == ["Walker2d-v5/true/seed0", "Walker2d-v5/mix/seed0"]


def test_other_runs_of_a_recorded_cell_are_numbered_and_counted_by_the_report(tmp_path: Path) -> None:
    into = results(tmp_path / "cells.jsonl", record("mix", 1, 1000.0), record("true", 1, 1200.0))
    again = results(tmp_path / "again.jsonl", record("mix", 1, 500.0, sitting="s2"))
    third = results(tmp_path / "third.jsonl", record("mix", 1, 900.0, sitting="s3"))
    assert merge([again, third], into, note="a second and third run").added == [
        "Walker2d-v5/mix/seed1/run2", "Walker2d-v5/mix/seed1/run3",
    ]  # fmt: skip
    assert merge([third], into).added == []  # the same run, already merged under its new key
    runs = [r for r in read_records(into) if r["config"] == "mix"]
    assert [(r.get("run"), r.get("note")) for r in runs] == [(None, None), (2, "a second and third run"),
                                                             (3, "a second and third run")]  # fmt: skip
    assert "Walker2d-v5/mix/seed1" in finished_keys(into)
    row = summarise(list(read_records(into)))["Walker2d-v5"]["mix"]
    assert row["runs"] == 3 and row["seeds"] == [1]


def test_a_line_that_is_no_record_is_refused_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    into = results(tmp_path / "cells.jsonl", record("true", 0, 1400.0))
    before = into.read_text()
    good = results(tmp_path / "good.jsonl", record("mix", 0, 1.0))
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"key": "x"}) + "\n")
    assert main([str(good), str(bad), "--into", str(into)]) == 2
    assert f"{bad}:1: not a grid record" in capsys.readouterr().err
    assert into.read_text() == before
    assert main([str(tmp_path / "missing.jsonl"), "--into", str(into)]) == 2
    assert main([str(good), "--into", str(into)]) == 0
    assert "added 1 (Walker2d-v5/mix/seed0)" in capsys.readouterr().out


def test_a_torn_last_line_is_skipped(tmp_path: Path) -> None:
    source = results(tmp_path / "new.jsonl", record("mix", 2, 1.0))
    with source.open("a") as out:
        out.write('{"key": "Walker2d-v5/mix/seed3", "env"')  # a kill while appending
    assert merge([source], tmp_path / "cells.jsonl").added == ["Walker2d-v5/mix/seed2"]
