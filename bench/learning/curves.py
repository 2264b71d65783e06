"""What a cell's training log says over time, small enough to keep in the results file."""

from __future__ import annotations

import csv
import math
from pathlib import Path

KEPT_COLUMNS = ("rollout/ep_rew_mean", "rollout/learned_ep_rew_mean", "reward/version")
KEPT_PREFIXES = ("reward/corr_", "reward/quality_", "feedback/")


def downsampled_progress(log_dir: Path, points: int = 50) -> dict[str, list[float | None]]:
    """Columns of the run's ``progress*.csv`` (earlier attempts first) at about ``points`` evenly
    spaced rows: ``timesteps``, the true training return, the held-out correlations and the
    labelled items per type (so which types the chooser picked, and when, stays on record)."""
    rows: list[dict[str, str]] = []
    files = sorted(log_dir.glob("progress.*.csv"), key=lambda p: int(p.stem.split(".")[1]))
    for path in [*files, log_dir / "progress.csv"]:
        if path.is_file():
            with path.open() as f:
                rows.extend(csv.DictReader(f))
    rows = [r for r in rows if r.get("time/total_timesteps")]
    if not rows:
        return {}
    stride = max(1, math.ceil(len(rows) / points))
    picked = rows[stride - 1 :: stride]
    if picked[-1] is not rows[-1]:
        picked.append(rows[-1])
    columns = sorted({k for r in rows for k in r if k in KEPT_COLUMNS or k.startswith(KEPT_PREFIXES)})
    curve: dict[str, list[float | None]] = {"timesteps": [float(r["time/total_timesteps"]) for r in picked]}
    for column in columns:
        curve[column] = [_number(r.get(column)) for r in picked]
    return curve


def _number(text: str | None) -> float | None:
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        return None
    return round(value, 4) if math.isfinite(value) else None
