"""The learning benchmark's driver: configs, the results file, and a real tiny grid that is
interrupted and resumed (two 4k-step cells through the public learner-client, one against a real
oracle-server), each cell recorded exactly once."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.learning.configs import config_args, is_learned, oracle_args
from bench.learning.grid import Cell, append_result, finished_keys, main, parse_cells

REPO = Path(__file__).resolve().parents[2]
SMALL_ORACLE = "--clusters 50 --calibration-steps 500 --calibration-segments 20 --workers 1"


def test_configs_compose_with_modifiers_and_name_what_is_unknown() -> None:
    assert config_args("mix+shift0")[-2:] == ["--reward-shift", "0"]
    assert config_args("mix_gate_agent+noclip")[-1] == "--no-reward-clip"
    assert config_args("mix+floor") == ["--types", "all", "--type-floor", "0.05"]
    assert config_args("mix+learnshift")[2:] == ["--learn-shift", "--no-shift-after-termination", "--reward-shift", "0"]
    assert config_args("mix+termshift")[2:] == ["--learn-shift", "--reward-shift", "0"]
    assert config_args("mix+fallshift") == ["--types", "all", "--learn-shift"]
    # the configs that ran before a default changed pin the default of their time
    for before in ("mix_before_h9i", "mix_before_h7", "mix_agent_types", "mix_gate_agent+noclip"):
        assert "--no-type-progress" in config_args(before)
    assert "--no-type-progress" not in config_args("mix")
    assert config_args("comparison") == ["--types", "comparison"]
    assert not is_learned("true+shift0") and is_learned("mix_mean")
    with pytest.raises(KeyError, match="unknown config 'nope'"):
        config_args("nope")
    with pytest.raises(KeyError, match="unknown modifier 'fast'"):
        config_args("mix+fast")
    assert config_args("comparison+noties") == ["--types", "comparison"]  # the oracle's, not the learner's
    assert config_args("comparison+random_segments") == ["--types", "comparison", "--segment-choice", "random"]
    assert oracle_args("comparison+noties+shift0") == ["--equal-fraction", "0"] and oracle_args("mix") == []
    assert oracle_args("mix+tiewindow") == ["--tie-window", "1000"]


def test_cells_named_by_their_keys_run_in_that_order(capsys: pytest.CaptureFixture[str]) -> None:
    cells = parse_cells("Walker2d-v5/mix+noclip/seed0, HalfCheetah-v5/mix_gate_agent+shift0/seed12")
    assert cells == [Cell("Walker2d-v5", "mix+noclip", 0), Cell("HalfCheetah-v5", "mix_gate_agent+shift0", 12)]
    assert [c.key for c in cells] == ["Walker2d-v5/mix+noclip/seed0", "HalfCheetah-v5/mix_gate_agent+shift0/seed12"]
    for bad in ("Walker2d-v5/mix", "Walker2d-v5/mix/0", "Walker2d-v5/mix/seedX"):
        with pytest.raises(ValueError, match="is not ENV/CONFIG/seedN"):
            parse_cells(bad)
    assert main(["--cells", "Walker2d-v5/mix/seed0,Walker2d-v5/nope/seed1"]) == 2
    assert "unknown config 'nope'" in capsys.readouterr().err


def test_a_torn_last_line_is_ignored_and_never_glued_onto(tmp_path: Path) -> None:
    results = tmp_path / "cells.jsonl"
    results.write_text(json.dumps({"key": "a"}) + "\n" + '{"key": "b", "eval')  # killed mid-write
    assert finished_keys(results) == {"a"}
    append_result(results, {"key": "c"})
    assert finished_keys(results) == {"a", "c"}
    assert results.read_text().splitlines()[-1] == json.dumps({"key": "c"})


def test_a_dry_run_says_what_each_cell_needs_and_starts_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    results, runs = tmp_path / "cells.jsonl", tmp_path / "runs"
    for key in ("Swimmer-v5/true/seed0", "Swimmer-v5/true/seed0/run2"):
        append_result(results, {"key": key})
    trained, halfway = runs / "Swimmer-v5/true/seed1", runs / "Swimmer-v5/true/seed2"
    for run_dir in (trained, halfway):
        run_dir.mkdir(parents=True)
        (run_dir / "agent.zip").write_bytes(b"")
    (trained / "summary.json").write_text(json.dumps({"timesteps": 2048}))
    (halfway / "summary.json").write_text(json.dumps({"timesteps": 1024}))
    argv = ["--envs", "Swimmer-v5", "--configs", "true", "--seeds", "0,1,2,3", "--timesteps", "2048",
            "--runs-dir", str(runs), "--results", str(results), "--dry-run"]  # fmt: skip
    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines == [
        "recorded  Swimmer-v5/true/seed0 (2 runs)",
        f"evaluate  Swimmer-v5/true/seed1 from {trained}",
        f"resume    Swimmer-v5/true/seed2 from {halfway}",
        "run       Swimmer-v5/true/seed3",
        f"1 of 4 cells recorded in {results}; 3 to run",
    ]
    assert not (runs / "Swimmer-v5/true/seed3").exists() and len(results.read_text().splitlines()) == 2


GRID_STEPS = 16_384
"""Long enough that the learned cell (~1,800 steps/s here) cannot finish between its first
checkpoint and the SIGTERM that interrupts it (at 4,096 it once did, on a loaded machine)."""


def _grid(tmp_path: Path) -> list[str]:
    return [
        sys.executable, "-m", "bench.learning.grid", "--envs", "Swimmer-v5", "--configs", "true,comparison",
        "--seeds", "0", "--timesteps", str(GRID_STEPS), "--budget", "24", "--episodes", "1",
        "--checkpoint-every", "512",
        "--runs-dir", str(tmp_path / "runs"), "--results", str(tmp_path / "cells.jsonl"),
        "--oracle-args", SMALL_ORACLE,
    ]  # fmt: skip


def _processes_under(path: Path) -> list[int]:
    """Live processes whose command line names ``path`` (the cells' run directories)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(path) in (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.mark.slow
def test_an_interrupted_grid_resumes_its_cell_and_records_every_cell_once(tmp_path: Path) -> None:
    results = tmp_path / "cells.jsonl"
    learned_dir = tmp_path / "runs" / "Swimmer-v5" / "comparison" / "seed0"
    log = (tmp_path / "first.log").open("wb")
    driver = subprocess.Popen(_grid(tmp_path), cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    try:
        deadline = time.monotonic() + 400
        while not (learned_dir / "agent.zip").is_file():  # the learned cell runs, and has a checkpoint
            assert driver.poll() is None, (tmp_path / "first.log").read_text()
            assert time.monotonic() < deadline, "the learned cell never checkpointed"
            time.sleep(0.2)
        assert finished_keys(results) == {"Swimmer-v5/true/seed0"}
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(timeout=90) != 0
    finally:
        if driver.poll() is None:
            driver.kill()
        log.close()
    time.sleep(1.0)
    assert _processes_under(tmp_path) == [], "the driver's learner, oracle or workers outlived it"
    assert finished_keys(results) == {"Swimmer-v5/true/seed0"}

    second = subprocess.run(_grid(tmp_path), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "1 of 2 cells already recorded" in second.stdout
    records = [json.loads(line) for line in results.read_text().splitlines()]
    assert [r["key"] for r in records] == ["Swimmer-v5/true/seed0", "Swimmer-v5/comparison/seed0"]
    learned = records[1]
    assert learned["resumed"] and learned["attempts"] == 2
    assert learned["timesteps"] >= GRID_STEPS and learned["asked_items"] > 0
    assert len(learned["eval_returns"]) == 1 and learned["eval_deterministic"]
    assert "resuming" in (learned_dir / "learner.log").read_text()
    assert learned["sitting"] and learned["sitting"] != records[0]["sitting"]  # two runs of the driver
    assert re.fullmatch(r"[0-9a-f]{40}(\+changes)?", learned["commit"]), learned["commit"]
    assert learned["cpu_s"]["training"] > 0 and records[0]["cpu_s"]["feedback"] == 0  # the true reward has none
    assert _processes_under(tmp_path) == []


@pytest.mark.slow
def test_a_grid_stopped_while_its_oracles_start_stops_and_starts_no_learner(tmp_path: Path) -> None:
    """SIGTERM while two oracles start up: the driver once went on, started both learners some 40 s
    later and ran their cells (the signal had gone to a Zenoh thread, and the main thread slept in
    one blocking wait)."""
    runs = tmp_path / "runs"
    command = [
        sys.executable, "-m", "bench.learning.grid", "--envs", "Swimmer-v5", "--configs", "comparison",
        "--seeds", "0,1", "--timesteps", str(GRID_STEPS), "--budget", "24", "--episodes", "1", "--parallel", "2",
        "--runs-dir", str(runs), "--results", str(tmp_path / "cells.jsonl"), "--oracle-args", SMALL_ORACLE,
    ]  # fmt: skip
    log = (tmp_path / "driver.log").open("wb")
    driver = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    oracle_logs = [runs / "Swimmer-v5" / "comparison" / f"seed{seed}" / "oracle.log" for seed in (0, 1)]
    try:
        deadline = time.monotonic() + 120
        while not all(path.is_file() for path in oracle_logs):
            assert driver.poll() is None and time.monotonic() < deadline, (tmp_path / "driver.log").read_text()
            time.sleep(0.05)
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(timeout=45) != 0  # the oracles' startup grace, not a whole cell
    finally:
        if driver.poll() is None:
            driver.kill()
        log.close()
    output = (tmp_path / "driver.log").read_text()
    assert output.count("[failed]") == 2 and "interrupted" in output, output
    assert not list(runs.rglob("learner.log")), "a learner started after the signal"
    time.sleep(1.0)
    assert _processes_under(tmp_path) == []


@pytest.mark.slow
def test_the_peer_is_a_cell_like_the_others(tmp_path: Path) -> None:
    """imitation's PreferenceComparisons through the same driver, recorded and evaluated the same way
    (Swimmer: a few thousand random steps on Walker2d hold no episode as long as a fragment)."""
    command = [
        sys.executable, "-m", "bench.learning.grid", "--envs", "Swimmer-v5", "--configs", "peer", "--seeds", "0",
        "--timesteps", "2048", "--budget", "12", "--episodes", "1", "--runs-dir", str(tmp_path / "runs"),
        "--results", str(tmp_path / "cells.jsonl"),
    ]  # fmt: skip
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    (record,) = [json.loads(line) for line in (tmp_path / "cells.jsonl").read_text().splitlines()]
    assert record["config"] == "peer" and record["feedback"] == {"comparison": 12}
    from bench.learning.peer import iteration_plan
    from experts.recipes import load_recipes

    iterations, total = iteration_plan(2048, load_recipes()["Swimmer-v5"].algorithm_kwargs["n_steps"] * 4)
    assert record["timesteps"] == (iterations + 1) * (total // iterations)  # the agent took the steps planned
    assert len(record["eval_returns"]) == 1
    assert record["curve"]["timesteps"][-1] == record["timesteps"]  # its training curve, as a learner's


def test_the_report_gives_iqm_intervals_ratios_and_a_figure(tmp_path: Path) -> None:
    from bench.learning.report import main as report

    def record(config: str, seed: int, value: float) -> dict[str, object]:
        curve = {"timesteps": [1000.0, 2000.0], "rollout/ep_rew_mean": [0.0, value]}
        return {"key": f"HalfCheetah-v5/{config}/seed{seed}", "env": "HalfCheetah-v5", "config": config, "seed": seed,
                "eval_return_mean": value, "steps_per_s": 100.0 if config == "true" else 80.0, "timesteps": 2000,
                "resumed": False, "reward_correlation": {"segment": 0.5}, "feedback": {"comparison": 10},
                "curve": curve, "sitting": f"sitting-{seed}"}  # fmt: skip

    results = tmp_path / "cells.jsonl"
    rows = [record("true", s, v) for s, v in enumerate((100.0, 200.0, 300.0))]
    rows += [record("mix", s, v) for s, v in enumerate((50.0, 100.0, 150.0))]
    rows[-1]["sitting"] = "alone"  # no true-reward cell to compare its speed with
    for r, agent in zip(rows, (4.0, 4.0, 4.0, 5.0, 6.0, 9.0), strict=True):
        r["cpu_s"] = {"agent": agent, "feedback": 1.0, "training": 0.5, "planning": 0.25} if r["config"] == "mix" \
            else {"agent": agent}  # fmt: skip
    rows[-1]["resumed"] = True  # its counts cover its last attempt only: left out
    rerun = {**record("comparison", 0, 30.0), "key": "HalfCheetah-v5/comparison/seed0/run2"}
    reruns = [record("comparison", 0, 10.0), rerun]
    rows += [{**r, "sitting": "alone"} for r in reruns]
    for r in rows:
        r["eval_returns"] = [r["eval_return_mean"]]
    # a deterministic rerun (the true reward's seed 0 again, beside another cell): timed, counted once
    rows.append({**record("true", 0, 100.0), "key": "HalfCheetah-v5/true/seed0/run2", "eval_returns": [100.0]})
    results.write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"torn')
    assert report([str(results)]) == 0
    table = results.with_suffix(".md").read_text()
    assert "| comparison | 1 (2) | 2,000 | 20 [" in table  # a seed run twice: the IQM counts both runs
    assert "| true | 3 (+1 identical) | 2,000 | 200 [" in table  # not 150, as 100, 100, 200, 300 would give
    assert "| mix | 3 | 2,000 | 100 [" in table and "| 0.50 | 80 (0.80, 2 of 3) | 0.50 | cmp 10 |" in table
    assert "mix >= 0.9x the true reward in at least one environment: **missed**, 0.50x in HalfCheetah-v5." in table
    assert "(of 2 with a true-reward cell in the same sitting): **met**, the slowest 0.80x" in table
    # per 1,000 steps (2,000 steps a cell): the mix's two counted cells, the true reward's three
    assert "mix 2.75 + 0.50 (0.25, 0.12); true 2.00." in table
    assert results.with_suffix(".png").stat().st_size > 10_000
    assert report([str(tmp_path / "missing.jsonl")]) == 2


def test_speeds_pair_within_a_sitting_and_targets_say_met_missed_or_so_far() -> None:
    from bench.learning.report import same_sitting, targets, without_shift

    def cell(end: str, wall_s: float, sitting: str = "") -> dict[str, object]:
        return {"finished_at": end, "wall_s": wall_s, "sitting": sitting}

    # side by side: the two trainings overlapped; one after the other: recorded as one sitting
    assert same_sitting(cell("2026-12-17T10:00:00+0000", 1000), cell("2026-12-17T10:01:00+0000", 1100))
    assert not same_sitting(cell("2026-12-17T10:00:00+0000", 1000), cell("2026-12-17T11:00:00+0000", 1000))
    assert same_sitting(cell("2026-12-17T10:00:00+0000", 10, "a"), cell("2026-12-17T11:00:00+0000", 10, "a"))

    def row(iqm: float, seeds: int, ci: tuple[float, float] = (0.0, 0.0)) -> dict[str, object]:
        return {"iqm": iqm, "seeds": list(range(seeds)), "ci": ci, "speed_ratios": []}

    table = {"HalfCheetah-v5": {"true": row(1000, 3), "comparison": row(850, 3, (700, 1000)), "peer": row(900, 3),
                                "mix": row(800, 3)}}  # fmt: skip
    lines = targets(table)  # type: ignore[arg-type]
    # "so far", and why: five of the six single types have no cells yet
    so_far = " (so far: no cells of rating, demonstration, correction, description, descriptive_preference)."
    best = "best single type (comparison) >= 0.8x the true reward's IQM"
    assert f"HalfCheetah-v5: {best}: **met**, 0.85x{so_far}" in lines
    assert f"HalfCheetah-v5: mix >= best single minus its CI half-width (700): **met**, 800{so_far}" in lines
    assert "HalfCheetah-v5: comparison-only >= the peer: **missed**, 850 against 900." in lines
    assert "mix >= 0.9x the true reward in at least one environment: **missed**, 0.80x in HalfCheetah-v5." in lines
    # a type that ran with the clip of before H9g is still a single type: the mix's bar is the best however it ran;
    # the mix of before H9g is judged beside today's, each under its name
    table["HalfCheetah-v5"] |= {"description+clip": row(950, 3, (900, 1000)), "comparison+clip": row(950, 3),
                                "mix_before_h9g": row(600, 3), "comparison+noties": row(2000, 3)}  # fmt: skip
    lines = targets(table)  # type: ignore[arg-type]
    so_far = " (so far: no cells of rating, demonstration, correction, descriptive_preference)."
    best, bar = "best single type (description+clip) >= 0.8x", "best single minus its CI half-width (900)"
    assert f"HalfCheetah-v5: {best} the true reward's IQM: **met**, 0.95x{so_far}" in lines
    assert f"HalfCheetah-v5: mix >= {bar}: **missed**, 800{so_far}" in lines
    assert f"HalfCheetah-v5: mix_before_h9g >= {bar}: **missed**, 600{so_far}" in lines
    assert "HalfCheetah-v5: comparison-only (comparison+clip) >= the peer: **met**, 950 against 900." in lines
    near_true = "mix_before_h9g >= 0.9x the true reward in at least one environment"
    assert f"{near_true}: **missed**, 0.60x in HalfCheetah-v5." in lines
    # a single type with fewer seeds than the best is not the bar yet, and says so
    table["HalfCheetah-v5"]["description"] = row(1200, 1)
    lines = targets(table)  # type: ignore[arg-type]
    assert f"HalfCheetah-v5: mix >= {bar}: **missed**, 800{so_far[:-2]}; description on 1 seed)." in lines
    assert "HalfCheetah-v5: description is above description+clip (1200 against 950) on 1 seed, fewer than 3: not " \
           "the bar yet." in lines  # fmt: skip
    for name in ("description", "description+clip", "comparison+clip", "mix_before_h9g", "comparison+noties"):
        del table["HalfCheetah-v5"][name]
    # without the survival shift, beside the same config with it
    table["Walker2d-v5"] = {
        "true": row(1000, 3),
        "mix": {**row(900, 3, (800, 1000)), "by_seed": [(0, 800.0), (1, 900.0), (2, 1000.0)]},
        "mix+shift0": row(450, 2, (300, 600)),
        "comparison+shift0": row(5, 1),
    }
    # without over with on the seeds both have: 450 against seeds 0-1's 850, not all three's 900
    assert without_shift(table) == [  # type: ignore[arg-type]
        "| Walker2d-v5 | comparison | not recorded | 5 (1 seed, 0.01x true) | - |",
        "| Walker2d-v5 | mix | 900 [800, 1000] (3 seeds, 0.90x true) | 450 [300, 600] (2 seeds, 0.45x true) | 0.53 |",
    ]
    del table["Walker2d-v5"]
    # an environment the return targets do not name is reported beside them; its speed counts with every cell's
    table["Hopper-v5"] = {"true": row(1000, 3), "rating+clip": row(300, 1),
                          "mix": {**row(2000, 3), "speed_ratios": [0.5]}}  # fmt: skip
    lines = targets(table)  # type: ignore[arg-type]
    assert "Hopper-v5: reported, not judged (the return targets name HalfCheetah-v5 and Walker2d-v5)." in lines
    assert not any(line.startswith("Hopper-v5: best single") for line in lines)
    assert "mix >= 0.9x the true reward in at least one environment: **missed**, 0.80x in HalfCheetah-v5." in lines
    assert any("the slowest 0.50x (Hopper-v5 mix)" in line for line in lines), lines
    assert not any(line.startswith("the same in the grid's environments") for line in lines)  # none paired there
    table["HalfCheetah-v5"]["mix"] = {**row(800, 3), "speed_ratios": [0.85, 0.79]}
    lines = targets(table)  # type: ignore[arg-type]
    assert any("every learned cell (of 3 with a" in line and "the slowest 0.50x (Hopper-v5 mix)" in line
               for line in lines), lines  # fmt: skip
    assert ("the same in the grid's environments (HalfCheetah-v5 and Walker2d-v5; 2 cells): **missed**, the slowest "
            "0.79x (HalfCheetah-v5 mix).") in lines  # fmt: skip
    table["HalfCheetah-v5"]["mix"] = {**row(800, 3), "speed_ratios": [0.85, 0.81]}
    assert ("the same in the grid's environments (HalfCheetah-v5 and Walker2d-v5; 2 cells): **met**, the slowest "
            "0.81x (HalfCheetah-v5 mix).") in targets(table)  # type: ignore[arg-type]  # fmt: skip
    table["HalfCheetah-v5"]["mix"] = row(800, 3)
    del table["Hopper-v5"]
    # against the true reward on the seeds the config has: a fourth true seed does not move a three-seed ratio
    from bench.learning.report import iqm_on_seeds_of

    table["HalfCheetah-v5"]["true"] = {**row(2000, 4), "by_seed": [(0, 1000.0), (1, 1000.0), (2, 1000.0), (3, 5000.0)]}
    assert iqm_on_seeds_of(table["HalfCheetah-v5"]["true"], row(900, 3)) == 1000.0
    assert iqm_on_seeds_of(table["HalfCheetah-v5"]["true"], row(900, 4)) == 2000.0  # all its seeds: its own IQM
    assert "mix >= 0.9x the true reward in at least one environment: **missed**, 0.80x in HalfCheetah-v5." in targets(
        table  # type: ignore[arg-type]
    )
    table["HalfCheetah-v5"]["true"] = row(1000, 3)
    # a miss that two decimals would round up to the bar shows a third
    table["HalfCheetah-v5"]["mix"] = row(896, 3)
    assert "mix >= 0.9x the true reward in at least one environment: **missed**, 0.896x in HalfCheetah-v5." in targets(
        table  # type: ignore[arg-type]
    )
