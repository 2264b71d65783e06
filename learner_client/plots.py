"""Learning curves of runs, from their SB3 CSV logs (``<run_dir>/logs/progress.csv``)."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def read_progress(run_dir: Path, columns: Sequence[str]) -> dict[str, np.ndarray]:
    """The given columns of a run's ``progress.csv``, after those of the earlier parts of a resumed
    run (``progress.1.csv``, ...); NaN where a row has no value."""
    logs = run_dir / "logs"
    parts = [*sorted(logs.glob("progress.*.csv"), key=lambda p: int(p.stem.split(".")[1])), logs / "progress.csv"]
    rows: list[dict[str, str]] = []
    for part in parts:
        if part.is_file():
            with part.open() as f:
                rows += list(csv.DictReader(f))
    return {c: np.array([float(r[c]) if r.get(c) not in (None, "") else np.nan for r in rows]) for c in columns}


def plot_runs(runs: Mapping[str, Path], out: Path, title: str) -> Path:
    """True episode return against steps for each run (and the learned reward's held-out
    correlation with the true reward, for runs that learned one); writes ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")  # no display here
    import matplotlib.pyplot as plt

    fig, (returns_ax, corr_ax) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (label, run_dir) in enumerate(runs.items()):
        colour = colours[i % len(colours)]  # one colour per run in both panels
        data = read_progress(run_dir, ["time/total_timesteps", "rollout/ep_rew_mean", "reward/corr_step"])
        steps = data["time/total_timesteps"]
        returns_ax.plot(steps, data["rollout/ep_rew_mean"], label=label, color=colour)
        if np.isfinite(data["reward/corr_step"]).any():
            corr_ax.plot(steps, data["reward/corr_step"], label=label, color=colour)
    returns_ax.set(xlabel="environment steps", ylabel="true episode return", title=title)
    corr_ax.set(xlabel="environment steps", ylabel="Pearson r, learned vs true reward", ylim=(-0.2, 1.0),
                title="learned reward on held-out segments")  # fmt: skip
    returns_ax.legend(fontsize=8)
    corr_ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
