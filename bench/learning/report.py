"""The learning grid's results as the field reports them: a table and a figure grid.

Reads the results file the driver appends to and writes, beside it, ``<stem>.md`` (per environment
and config: the interquartile mean over seeds of the final policy's deterministic true return, with
a 95 % stratified-bootstrap interval from ``rliable``; the ratio to the true-reward config; steps/s
against the true-reward cells of the same sitting; the items asked per type; the issue's targets,
each met or missed; the single types ranked) and ``<stem>.png``
(a panel per environment, a training curve per config with its band over seeds, and the shipped
experts' and random actions' returns as reference lines).

Run:  python -m bench.learning.report bench/results/learning/cells.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

BOOTSTRAP_REPS = 5000
SINGLE_TYPES = ("rating", "comparison", "demonstration", "correction", "description", "descriptive_preference")
SINGLE_TYPE_MODIFIERS = ("clip",)
"""Modifiers that keep a config a single type of the grid: ``<type>+clip`` ran on the learner's clip before H9g."""
MIX_CONFIGS = ("mix", "mix_before_h9i", "mix_before_h9g")
"""The uncertainty-weighted mixes the targets judge: today's default and those before H9i and H9g, each under its
name."""
GRID_ENVS = ("HalfCheetah-v5", "Walker2d-v5")
"""The environments the issue's 500k return targets name; another (Hopper-v5, for the survival shift) is reported
beside them, its speed judged with every learned cell's, its returns not."""
FULL_SEEDS = 3
"""Seeds per config the issue's grid asks for: a target judged on fewer is marked "so far"."""
SPEED_TARGET = 0.8
PAPER_RANKING = (
    "the paper (Fig. 3: offline data of 10,000 items per type, five seeds): descriptive feedback and descriptive "
    "preferences generally best, demonstrations best in Swimmer-v5"
)
SHORT = {"rating": "rat", "comparison": "cmp", "demonstration": "demo", "correction": "corr", "description": "desc",
         "descriptive_preference": "dpref"}  # fmt: skip


def single_type(config: str) -> str | None:
    """The feedback type ``config`` asks alone (``description+clip``: description), or None."""
    base, *modifiers = config.split("+")
    return base if base in SINGLE_TYPES and set(modifiers) <= set(SINGLE_TYPE_MODIFIERS) else None


def load_records(results: Path) -> list[dict[str, Any]]:
    records = []
    for line in results.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a torn line from a killed driver: its cell reruns
    return records


def iqm_with_interval(values: Sequence[float], seed: int = 0) -> tuple[float, float, float]:
    """Interquartile mean of ``values`` (one per seed) and its 95 % stratified-bootstrap interval."""
    from rliable import library as rly
    from rliable import metrics

    scores = {"x": np.asarray(values, dtype=np.float64).reshape(-1, 1)}
    np.random.seed(seed)  # rliable's bootstrap draws from numpy's global generator
    points, intervals = rly.get_interval_estimates(
        scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=BOOTSTRAP_REPS
    )
    return float(points["x"][0]), float(intervals["x"][0, 0]), float(intervals["x"][1, 0])


def reference_returns(env_id: str) -> dict[str, float]:
    """The shipped experts' mean return and random actions' (their committed evaluation)."""
    from experts.loading import SHIPPED_EXPERT_DIR

    path = SHIPPED_EXPERT_DIR / env_id / "evaluation.json"
    if not path.is_file():
        return {}
    evaluation = json.loads(path.read_text())
    kept = [evaluation["experts"][name]["mean"] for name in evaluation["kept"]]
    return {"expert": float(np.mean(kept)), "random": float(evaluation["random"]["mean"])}


def _interval(record: dict[str, Any]) -> tuple[float, float] | None:
    """When the cell trained, in seconds since the epoch (its evaluation, after, is not counted)."""
    if "finished_at" not in record:
        return None
    end = datetime.strptime(record["finished_at"], "%Y-%m-%dT%H:%M:%S%z").timestamp()
    return end - float(record["wall_s"]), end


def same_sitting(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two cells ran under the same conditions: recorded as one sitting of the driver, or
    side by side (their training overlapped for at least half of the shorter one)."""
    if a.get("sitting") and a.get("sitting") == b.get("sitting"):
        return True
    ia, ib = _interval(a), _interval(b)
    if ia is None or ib is None:
        return False
    overlap = min(ia[1], ib[1]) - max(ia[0], ib[0])
    return overlap >= 0.5 * min(ia[1] - ia[0], ib[1] - ib[0])


def speed_ratios(record: dict[str, Any], records: Sequence[dict[str, Any]]) -> list[float]:
    """``record``'s env steps/s over each true-reward cell of its environment in the same sitting."""
    return [
        record["steps_per_s"] / other["steps_per_s"]
        for other in records
        if other is not record and other["env"] == record["env"] and other["config"] == "true"
        and other["steps_per_s"] > 0 and same_sitting(record, other)
    ]  # fmt: skip


def summarise(records: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per environment and config: IQM and interval of the final returns, and the cells' means."""
    cells: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        cells[(record["env"], record["config"])].append(record)
    table: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for (env, config), group in sorted(cells.items()):
        samples = distinct_runs(group)
        returns = [r["eval_return_mean"] for r in samples]
        iqm, low, high = iqm_with_interval(returns)
        table[env][config] = {
            "seeds": sorted({r["seed"] for r in group}),
            "runs": len(samples),  # more than the seeds where a seed was run again (the IQM counts every run)
            "repeats": len(group) - len(samples),
            "returns": returns,
            "by_seed": [(r["seed"], r["eval_return_mean"]) for r in samples],
            "iqm": iqm,
            "ci": (low, high),
            "steps_per_s": float(np.mean([r["steps_per_s"] for r in group])),
            "timesteps": int(np.mean([r["timesteps"] for r in group])),
            "resumed": sum(bool(r["resumed"]) for r in group),
            "segment_corr": _mean_of(group, "segment"),
            "step_corr": _mean_of(group, "step"),
            "items": _items_per_type(group),
            # per cell with a same-sitting true-reward cell: its mean ratio to them
            "speed_ratios": [float(np.mean(x)) for r in group if (x := speed_ratios(r, records))],
            "cpu_per_kstep": _cpu_per_kstep(group),
        }
    return table


def distinct_runs(group: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``group``'s runs less those that repeat an earlier run of their seed episode for episode: PPO on the true
    reward is deterministic (a second run of a seed, there to time a learned cell beside it, returned 1,688.5 again
    on Walker2d-v5), and counting one sample twice would move the IQM (1,402 to 1,509). A learned cell's rerun differs
    (answers arrive asynchronously) and counts."""
    seen: set[tuple[int, tuple[float, ...]]] = set()
    kept = []
    for record in group:
        episodes = (int(record["seed"]), tuple(float(x) for x in record.get("eval_returns", ())))
        if episodes[1] and episodes in seen:
            continue
        seen.add(episodes)
        kept.append(record)
    return kept


def iqm_on_seeds_of(reference: dict[str, Any], row: dict[str, Any]) -> float:
    """``reference``'s IQM over the seeds ``row`` has (a config run on seeds 0-2 against the true
    reward's 0-2, not its 0-3), or over all of its runs where it has none of them."""
    seeds = set(row.get("seeds", ()))
    returns = [value for seed, value in reference.get("by_seed", ()) if seed in seeds]
    if not returns or len(returns) == len(reference.get("by_seed", ())):
        return float(reference["iqm"])
    return iqm_with_interval(returns)[0]


def _ratio(row: dict[str, Any], true: dict[str, Any] | None) -> float | None:
    """``row``'s IQM over the true reward's on the same seeds (None without a positive one)."""
    if not true:
        return None
    reference = iqm_on_seeds_of(true, row)
    return row["iqm"] / reference if reference > 0 else None


def _cpu_per_kstep(group: list[dict[str, Any]]) -> dict[str, float]:
    """Mean CPU seconds per 1,000 env steps, per process, over the cells that counted them in one
    attempt (a resumed cell's counts cover its last attempt only)."""
    counted = [r for r in group if r.get("cpu_s") and not r["resumed"] and r["timesteps"]]
    names = sorted({name for r in counted for name in r["cpu_s"]})
    return {n: float(np.mean([r["cpu_s"].get(n, 0.0) * 1e3 / r["timesteps"] for r in counted])) for n in names}


def _mean_of(group: list[dict[str, Any]], key: str) -> float | None:
    values = [r["reward_correlation"][key] for r in group if key in r.get("reward_correlation", {})]
    return float(np.mean(values)) if values else None


def _items_per_type(group: list[dict[str, Any]]) -> dict[str, float]:
    """Mean training items per type at the end (a description counts one per cluster)."""
    totals: dict[str, float] = defaultdict(float)
    for r in group:
        for name, n in r.get("feedback", {}).items():
            totals[name] += n / len(group)
    return dict(totals)


def markdown(table: dict[str, dict[str, dict[str, Any]]], results: Path) -> str:
    lines = [f"# Learning grid: `{results.name}`", ""]
    lines.append(
        "Final policy: deterministic true return over 10 episodes (`learner-client evaluate`); IQM over seeds "
        f"with a 95 % stratified-bootstrap interval (rliable, {BOOTSTRAP_REPS} reps), every run of a seed counted, "
        "except one that repeats an earlier run episode for episode (PPO on the true reward is deterministic: "
        "\"+N identical\", timed but counted once). Steps/s: the agent's env "
        "steps per second; in brackets, over the true-reward cell of the same sitting (side by side, or one "
        "after the other in one run of the driver), the mean over the cells that had one and how many did. "
        "Items: training items per type (a description gives one per cluster it covers). / true: over the true "
        "reward's IQM on the seeds the config has."
    )
    for env, configs in table.items():
        refs = reference_returns(env)
        true = configs.get("true")
        lines += ["", f"## {env}", ""]
        if refs:
            lines.append(f"References: shipped experts {refs['expert']:.0f}, random actions {refs['random']:.0f}.")
            lines.append("")
        header = "| config | seeds (runs) | steps | IQM return [95 % CI] | / true | steps/s (/ true) | r seg. | items |"
        lines.append(header)
        lines.append("|---|---|---|---|---|---|---|---|")
        for config, row in configs.items():
            ratio = "-" if (x := _ratio(row, true)) is None else f"{x:.2f}"
            speed = f"{row['steps_per_s']:.0f}"
            if row["speed_ratios"] and config != "true":
                cells = row["runs"] + row["repeats"]
                speed += f" ({np.mean(row['speed_ratios']):.2f}, {len(row['speed_ratios'])} of {cells})"
            corr = f"{row['segment_corr']:.2f}" if row["segment_corr"] is not None else "-"
            items = ", ".join(f"{SHORT.get(k, k)} {v:.0f}" for k, v in row["items"].items() if v) or "-"
            low, high = row["ci"]
            runs = f" ({row['runs']})" if row["runs"] != len(row["seeds"]) else ""
            if row["repeats"]:
                runs += f" (+{row['repeats']} identical)"
            lines.append(
                f"| {config} | {len(row['seeds'])}{runs} | {row['timesteps']:,} "
                f"| {row['iqm']:.0f} [{low:.0f}, {high:.0f}] | {ratio} | {speed} | {corr} | {items} |"
            )
        cpu = [f"{config} {_cpu_text(row['cpu_per_kstep'])}" for config, row in configs.items() if row["cpu_per_kstep"]]
        if cpu:
            lines += ["", "CPU seconds per 1,000 env steps, the agent's process + the feedback process "
                      "(of it reward training, query planning): " + "; ".join(cpu) + "."]  # fmt: skip
        ranked = sorted((c for c in configs if single_type(c)), key=lambda c: -configs[c]["iqm"])
        if ranked:
            lines += ["", "Single types ranked by IQM: " + " > ".join(ranked) + f"; {PAPER_RANKING}."]
    unshifted = without_shift(table)
    if unshifted:
        lines += ["", "## Without the survival shift", "",
                  "Each `+shift0` config beside the same config with the learner's default shift (a constant added "
                  "to the standardised learned reward, which keeps being alive worth something where episodes end "
                  "on a fall): what the learned reward does on its own. IQM [95 % CI] (seeds, / the true reward's "
                  "IQM); the last column, the IQM without the shift over the IQM with it on the same seeds.", "",
                  "| environment | config | with the shift | without it | without / with |", "|---|---|---|---|---|",
                  *unshifted]  # fmt: skip
    lines += ["", "## Targets", "", *(f"- {line}" for line in targets(table))]
    lines += ["", "Why a target is missed, from measurements (items and gates per type over training, the "
              "chooser's picks, CPU per process): `bench/results/learning/diagnosis.md`."]  # fmt: skip
    return "\n".join(lines) + "\n"


def without_shift(table: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """Table rows, per environment, of each ``<config>+shift0`` beside ``<config>`` (where recorded): each
    IQM with its CI, seeds and ratio to the true reward's IQM, and the IQM without the shift over the IQM with
    it on the same seeds."""
    lines = []
    for env, configs in table.items():
        true = configs.get("true")
        for config, row in sorted(configs.items()):
            base = config.removesuffix("+shift0")
            if base == config:
                continue
            shifted = configs.get(base)
            # with the shift, on this row's seeds
            same_seeds = None if shifted is None else iqm_on_seeds_of(shifted, row)
            kept = "-" if same_seeds is None or same_seeds <= 0 else f"{row['iqm'] / same_seeds:.2f}"
            with_it = "not recorded" if shifted is None else _with_ratio(shifted, true)
            lines.append(f"| {env} | {base} | {with_it} | {_with_ratio(row, true)} | {kept} |")
    return lines


def _with_ratio(row: dict[str, Any], true: dict[str, Any] | None) -> str:
    ratio = "" if (x := _ratio(row, true)) is None else f", {x:.2f}x true"
    seeds = len(row["seeds"])
    low, high = row["ci"]
    ci = f" [{low:.0f}, {high:.0f}]" if seeds > 1 else ""
    return f"{row['iqm']:.0f}{ci} ({_seeds_text(seeds)}{ratio})"


def _seeds_text(seeds: int) -> str:
    return f"{seeds} seed{'s' if seeds != 1 else ''}"


def _cpu_text(cpu: dict[str, float]) -> str:
    text = f"{cpu.get('agent', 0.0):.2f}"
    if cpu.get("feedback"):
        text += f" + {cpu['feedback']:.2f} ({cpu.get('training', 0.0):.2f}, {cpu.get('planning', 0.0):.2f})"
    return text


def _so_far(rows: dict[str, dict[str, Any]], missing: Sequence[str] = ()) -> str:
    """The note " (so far: ...)" naming the types with no cells yet and the rows with fewer than the grid's seeds
    (any of which could still move the verdict), or nothing when none are."""
    parts = [f"no cells of {', '.join(missing)}"] if missing else []
    for name, row in rows.items():
        if len(row["seeds"]) < FULL_SEEDS:
            parts.append(f"{name} on {_seeds_text(len(row['seeds']))}")
    return f" (so far: {'; '.join(parts)})" if parts else ""


def _ratio_text(ratio: float, bar: float) -> str:
    """``ratio`` to two decimals, or three where two would round a miss up to the bar (0.796 < 0.8)."""
    return f"{ratio:.3f}" if (round(ratio, 2) >= bar) != (ratio >= bar) else f"{ratio:.2f}"


def _verdict(met: bool) -> str:
    return "**met**" if met else "**missed**"


def targets(table: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """The issue's targets at the grid's horizon, each met or missed on the cells recorded, "so far"
    where seeds or configs are still missing (the 300k check has a file of its own)."""
    lines, near_true = [], []
    for env, configs in table.items():
        true = configs.get("true")
        if env not in GRID_ENVS:
            lines.append(f"{env}: reported, not judged (the return targets name {' and '.join(GRID_ENVS)}).")
            continue
        if true is None or true["iqm"] <= 0:
            lines.append(f"{env}: no true-reward cell, no ratios.")
            continue
        # The best single type however it ran (with the clip or without): the mix's bar is the higher one, among
        # the rows with the most seeds (a row of one seed has no interval: it would set a bar of its one run).
        singles = {c: row for c, row in configs.items() if single_type(c)}
        covered = {single_type(c) for c in singles}
        missing = [t for t in SINGLE_TYPES if t not in covered]
        mixes = {c: configs[c] for c in MIX_CONFIGS if c in configs}
        if singles:
            enough = min(FULL_SEEDS, max(len(row["seeds"]) for row in singles.values()))
            eligible = {c: row for c, row in singles.items() if len(row["seeds"]) >= enough}
            best = max(eligible, key=lambda c: eligible[c]["iqm"])
            fewer = sorted((c for c in singles if c not in eligible and singles[c]["iqm"] > eligible[best]["iqm"]),
                           key=lambda c: -singles[c]["iqm"])  # fmt: skip
            for name in fewer:
                lines.append(f"{env}: {name} is above {best} ({singles[name]['iqm']:.0f} against "
                             f"{eligible[best]['iqm']:.0f}) on {_seeds_text(len(singles[name]['seeds']))}, fewer than "
                             f"{enough}: not the bar yet.")  # fmt: skip
            ratio = _ratio(singles[best], true) or 0.0
            note = _so_far({"true": true, **singles}, missing)
            lines.append(f"{env}: best single type ({best}) >= 0.8x the true reward's IQM: {_verdict(ratio >= 0.8)}, "
                         f"{_ratio_text(ratio, 0.8)}x{note}.")  # fmt: skip
            low, high = singles[best]["ci"]
            bar = singles[best]["iqm"] - (high - low) / 2
            for name, mix in mixes.items():
                note = _so_far({name: mix, **singles}, missing)
                lines.append(f"{env}: {name} >= best single minus its CI half-width ({bar:.0f}): "
                             f"{_verdict(mix['iqm'] >= bar)}, {mix['iqm']:.0f}{note}.")  # fmt: skip
        for name, mix in mixes.items():
            near_true.append((env, name, _ratio(mix, true) or 0.0, _so_far({"true": true, name: mix})))
        for name in (c for c in configs if single_type(c) == "comparison"):
            if "peer" in configs:
                ours, peer = configs[name], configs["peer"]
                label = "comparison-only" + ("" if name == "comparison" else f" ({name})")
                note = _so_far({name: ours, "peer": peer})
                lines.append(f"{env}: {label} >= the peer: {_verdict(ours['iqm'] >= peer['iqm'])}, "
                             f"{ours['iqm']:.0f} against {peer['iqm']:.0f}{note}.")  # fmt: skip
    for name in MIX_CONFIGS:
        ratios = [(env, ratio, note) for env, mix, ratio, note in near_true if mix == name]
        if ratios:
            env, ratio, note = max(ratios, key=lambda x: x[1])
            lines.append(f"{name} >= 0.9x the true reward in at least one environment: {_verdict(ratio >= 0.9)}, "
                         f"{_ratio_text(ratio, 0.9)}x in {env}{note}.")  # fmt: skip
    paired = [(env, config, ratio) for env, configs in table.items() for config, row in configs.items()
              if config != "true" for ratio in row["speed_ratios"]]  # fmt: skip
    if paired:
        lines.append(f"learner steps/s >= {SPEED_TARGET}x plain PPO in every learned cell (of {len(paired)} with a "
                     f"true-reward cell in the same sitting): {_slowest(paired)}.")  # fmt: skip
        # Where PPO runs another recipe (SB3's defaults on Hopper-v5: a 64 x 64 policy whose step costs a third of the
        # grid's), the learner's fixed cost weighs more: the grid's own environments are shown apart as well.
        in_grid = [(env, config, ratio) for env, config, ratio in paired if env in GRID_ENVS]
        if in_grid and len(in_grid) < len(paired):
            lines.append(f"the same in the grid's environments ({' and '.join(GRID_ENVS)}; {len(in_grid)} cells): "
                         f"{_slowest(in_grid)}.")  # fmt: skip
    return lines


def _slowest(paired: Sequence[tuple[str, str, float]]) -> str:
    """The speed target's verdict on ``(env, config, ratio)`` cells: met or missed, and the slowest."""
    env, config, worst = min(paired, key=lambda x: x[2])
    return f"{_verdict(worst >= SPEED_TARGET)}, the slowest {_ratio_text(worst, SPEED_TARGET)}x ({env} {config})"


def plot(records: list[dict[str, Any]], out: Path) -> None:
    """A panel per environment; per config the mean training curve over seeds and its min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({r["env"] for r in records})
    fig, axes = plt.subplots(1, len(envs), figsize=(6 * len(envs), 4.2), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        by_config: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in records:
            if r["env"] == env:
                by_config[r["config"]].append(r)
        for config, group in sorted(by_config.items()):
            curves = [_curve(r) for r in group]
            curves = [c for c in curves if len(c[0])]
            if not curves:
                continue
            grid = np.linspace(0, min(c[0][-1] for c in curves), 60)
            values = np.array([np.interp(grid, x, y) for x, y in curves])
            line = ax.plot(grid, values.mean(axis=0), label=f"{config} (n={len(curves)})", lw=1.6)[0]
            ax.fill_between(grid, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.15)
        for name, value in reference_returns(env).items():
            ax.axhline(value, ls="--", lw=1, color="black" if name == "expert" else "grey")
            ax.text(0, value, f" {name}", va="bottom", fontsize=8)
        ax.set_title(env)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("true episode return (training)")
        ax.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _curve(record: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    curve = record.get("curve", {})
    pairs = [(x, y) for x, y in zip(curve.get("timesteps", []), curve.get("rollout/ep_rew_mean", []), strict=False)
             if y is not None]  # fmt: skip
    if not pairs:
        return np.zeros(0), np.zeros(0)
    x, y = zip(*pairs, strict=True)
    return np.asarray(x), np.asarray(y)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.report", description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path, nargs="?", default=Path("bench/results/learning/cells.jsonl"))
    args = p.parse_args(argv)
    if not args.results.is_file():
        print(f"report: no results file at {args.results}", file=sys.stderr)
        return 2
    records = load_records(args.results)
    if not records:
        print(f"report: {args.results} holds no finished cells", file=sys.stderr)
        return 2
    table = summarise(records)
    md, png = args.results.with_suffix(".md"), args.results.with_suffix(".png")
    md.write_text(markdown(table, args.results))
    plot(records, png)
    print(f"wrote {md} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
