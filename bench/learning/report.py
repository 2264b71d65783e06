"""The learning grid's results as the field reports them: a table and a figure grid.

Reads the results file the driver appends to and writes, beside it, ``<stem>.md`` (per environment
and config: the interquartile mean over seeds of the final policy's deterministic true return, with
a 95 % stratified-bootstrap interval from ``rliable``; the ratio to the true-reward config; steps/s
against the true-reward cells of the same sitting; the items asked per type) and ``<stem>.png``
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
from pathlib import Path
from typing import Any

import numpy as np

BOOTSTRAP_REPS = 5000
SHORT = {"rating": "rat", "comparison": "cmp", "demonstration": "demo", "correction": "corr", "description": "desc",
         "descriptive_preference": "dpref"}  # fmt: skip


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


def summarise(records: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per environment and config: IQM and interval of the final returns, and the cells' means."""
    cells: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for record in records:
        cells[(record["env"], record["config"])].append(record)
    table: dict[str, dict[str, dict[str, Any]]] = defaultdict(dict)
    for (env, config), group in sorted(cells.items()):
        returns = [r["eval_return_mean"] for r in group]
        iqm, low, high = iqm_with_interval(returns)
        table[env][config] = {
            "seeds": sorted(r["seed"] for r in group),
            "returns": returns,
            "iqm": iqm,
            "ci": (low, high),
            "steps_per_s": float(np.mean([r["steps_per_s"] for r in group])),
            "timesteps": int(np.mean([r["timesteps"] for r in group])),
            "resumed": sum(bool(r["resumed"]) for r in group),
            "segment_corr": _mean_of(group, "segment"),
            "step_corr": _mean_of(group, "step"),
            "items": _items_per_type(group),
        }
    return table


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
        f"with a 95 % stratified-bootstrap interval (rliable, {BOOTSTRAP_REPS} reps). Steps/s: the agent's env "
        "steps per second, relative to the true-reward cells of the same grid. Items: training items per type "
        "(a description gives one per cluster it covers)."
    )
    for env, configs in table.items():
        refs = reference_returns(env)
        true = configs.get("true")
        lines += ["", f"## {env}", ""]
        if refs:
            lines.append(f"References: shipped experts {refs['expert']:.0f}, random actions {refs['random']:.0f}.")
            lines.append("")
        lines.append("| config | seeds | steps | IQM return [95 % CI] | / true | steps/s (/ true) | r seg. | items |")
        lines.append("|---|---|---|---|---|---|---|---|")
        for config, row in configs.items():
            ratio = f"{row['iqm'] / true['iqm']:.2f}" if true and true["iqm"] > 0 else "-"
            speed = f"{row['steps_per_s']:.0f}"
            if true and config != "true":
                speed += f" ({row['steps_per_s'] / true['steps_per_s']:.2f})"
            corr = f"{row['segment_corr']:.2f}" if row["segment_corr"] is not None else "-"
            items = ", ".join(f"{SHORT.get(k, k)} {v:.0f}" for k, v in row["items"].items() if v) or "-"
            low, high = row["ci"]
            lines.append(
                f"| {config} | {len(row['seeds'])} | {row['timesteps']:,} | {row['iqm']:.0f} [{low:.0f}, {high:.0f}] "
                f"| {ratio} | {speed} | {corr} | {items} |"
            )
    return "\n".join(lines) + "\n"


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
