"""``oracle-ship-experts --env Hopper-v5``: put a trained ensemble into the package, as plain arrays.

Reads what ``oracle-train-experts`` kept (``<from>/<env>/evaluation.json`` and the kept SB3 zips
with their normalisation) and writes, under ``<to>/<env>/`` (by default the package's
``experts/shipped/``, where the oracle looks when no ``--expert-dir`` is given):

- each kept expert as ``<algorithm>_seed<k>.policy.npz`` (actor weights and normalisation only);
- ``--checkpoints`` checkpoints of rising quality of the best seed, for the calibration set;
- ``evaluation.json``, from which ``oracle-model-card`` writes the model card.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from experts.loading import ALGORITHMS, SHIPPED_EXPERT_DIR, ObsNormalization, normalization_path
from experts.policy_file import POLICY_SUFFIX, export_policy
from experts.train import EVALUATION_SEED, evaluate


def ship(source: Path, target: Path, algorithm: str) -> int:
    """Export one SB3 zip (and its normalisation) as a policy file; its size in bytes."""
    model = ALGORITHMS[algorithm].load(source, device="cpu")
    stats = normalization_path(source)
    normalization = ObsNormalization.load(stats) if stats.is_file() else None
    export_policy(model, normalization, algorithm).save(target)
    return target.stat().st_size


def rising_checkpoints(paths: Sequence[Path], n: int) -> list[Path]:
    """``n`` checkpoints spread evenly over the first 80 % of training (the final policy is the expert)."""
    if n <= 0 or not paths:
        return []
    early = list(paths[: max(1, int(len(paths) * 0.8))])
    picks = np.unique(np.linspace(0, len(early) - 1, min(n, len(early))).round().astype(int))
    return [early[i] for i in picks]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="oracle-ship-experts",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", required=True)
    parser.add_argument(
        "--from", dest="source", type=Path, default=Path("expert_training"), help="oracle-train-experts --out"
    )
    parser.add_argument("--to", type=Path, default=SHIPPED_EXPERT_DIR)
    parser.add_argument("--checkpoints", type=int, default=4, help="checkpoints of the best seed for calibration")
    args = parser.parse_args(argv)
    env_dir = args.source / args.env
    record_path = env_dir / "evaluation.json"
    if not record_path.is_file():
        print(
            f"oracle-ship-experts: no {record_path}: run oracle-train-experts --env {args.env} first", file=sys.stderr
        )
        return 1
    record = json.loads(record_path.read_text())
    algorithm, kept = record["algorithm"], record["kept"]
    out = args.to / args.env
    if out.exists():
        shutil.rmtree(out)
    total = 0
    for seed in kept:
        total += ship(env_dir / f"{algorithm}_{seed}.zip", out / f"{algorithm}_{seed}{POLICY_SUFFIX}", algorithm)
    best = kept[0]  # ranked best first by oracle-train-experts
    checkpoints = sorted((env_dir / "checkpoints").glob(f"{best}_step_*.zip"))
    chosen = rising_checkpoints(checkpoints, args.checkpoints)
    for checkpoint in chosen:
        name = checkpoint.name.removesuffix(".zip")
        total += ship(checkpoint, out / "checkpoints" / f"{name}{POLICY_SUFFIX}", algorithm)
    if "random" not in record:  # trained before random baselines were recorded
        record["random"] = asdict(evaluate(None, args.env, int(record["episodes"]), seed=EVALUATION_SEED))
        record_path.write_text(json.dumps(record, indent=2) + "\n")
    (out / "evaluation.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"{args.env}: {len(kept)} experts and {len(chosen)} checkpoints in {out} ({total / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
