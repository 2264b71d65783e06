"""Whether a run's answers identify the survival shift: the learnt level of its last reward models against the one
its recorded true returns imply.

``--learn-shift`` fits the level at which segments cut short by a fall lose what the answers say their missing
steps were worth (``learner_client/reward/level.py``). This refits it offline on a finished run of any config: the
run's last published models (``reward_models.npz``, combined and gated as the run's settings say), its own answered
items of each type, read as the trainer reads them (``fit_level``: the latest pairs of unequal lengths, the latest
ratings and descriptions). The reference is the
level the true reward has in the same units: each recorded segment's true return regressed on its summed joint
reward and its length (``return ~ sigma * sum(J) + mu * length``: ``mu / sigma``), over the run's last segments.

Run:  python -m bench.learning.level_check runs/grid/Hopper-v5/mix/seed0 [more runs]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import FeedbackType

TRUE_SEGMENTS = 300
"""The run's last recorded segments the true level is measured on."""


@dataclass(frozen=True)
class LevelCheck:
    """One run's learnt level (pooled and each source's: level, informative items) and its true level."""

    run_dir: Path
    learnt: float | None
    sources: dict[str, tuple[float, int]]
    true_level: float | None
    paid_shift: float
    """The shift the run itself was paid with (its ``--reward-shift``, or its own learnt level)."""
    fit_cpu_s: float
    """CPU time of the fit (what the trainer spends on each publication with these models and items)."""


def check(run_dir: Path) -> LevelCheck:
    """Refit the level on ``run_dir``'s answers and measure its true one.

    Raises:
        FileNotFoundError: not a learned-reward run (no ``reward_models.npz``, ``feedback.sqlite``).
    """
    from bench.learning.items_needed import read_run
    from bench.learning.posture import learned_reward
    from learner_client.reward.labels import TypeDataset, labelled_items
    from learner_client.reward.level import fit_level

    if not (run_dir / "feedback.sqlite").is_file():
        raise FileNotFoundError(f"{run_dir / 'feedback.sqlite'} does not exist: not a learner run")
    learned = learned_reward(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    answered, segments = read_run(run_dir)
    if not segments:
        raise ValueError("the run recorded no segment with its true rewards")
    learned(segments[0].observations[:1], segments[0].actions[:1])  # builds the snapshot (the encoder's width)
    joint, stats = learned.joint, learned.joint.stats()
    assert joint.snapshot is not None and stats is not None
    snapshot = joint.snapshot
    datasets: dict[FeedbackType, TypeDataset] = {}
    for query, reply in answered:
        feedback_type = query.feedback_type
        if feedback_type not in snapshot.trained or feedback_type is FeedbackType.DEMONSTRATION:
            continue  # a demonstration needs a simulator for its random side, and has no length to learn from
        if feedback_type not in datasets:
            datasets[feedback_type] = TypeDataset(feedback_type, int(config["segment_length"]), snapshot.encoder.dim)
        datasets[feedback_type].add(labelled_items(query, reply, snapshot.encoder))
    combined = joint.combined_raw(snapshot, stats)
    started = time.process_time()
    fit = fit_level(combined, {t: d.arrays() for t, d in datasets.items()})
    fit_cpu_s = time.process_time() - started
    last = segments[-TRUE_SEGMENTS:]
    steps = np.array([len(s.observations) for s in last])
    scored = combined(np.concatenate([snapshot.encoder.raw(s.observations, s.actions) for s in last]))  # one call
    sums = np.add.reduceat(scored, np.cumsum(steps) - steps)  # per segment, from where each starts
    lengths = steps.astype(np.float64)
    returns = np.array([s.true_return for s in last])
    true_level = None
    if len(set(lengths.tolist())) > 1:
        (sigma, mu), *_ = np.linalg.lstsq(np.stack([sums, lengths], axis=1), returns, rcond=None)
        true_level = float(mu / sigma) if sigma > 0 else None
    return LevelCheck(run_dir, fit.level, dict(fit.sources), true_level, joint.shift_of(snapshot), fit_cpu_s)


def _shown(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def row(result: LevelCheck) -> str:
    sources = ", ".join(f"{name} {level:.2f} ({n})" for name, (level, n) in sorted(result.sources.items())) or "-"
    return (f"| `{result.run_dir}` | {_shown(result.learnt)} | {sources} | {_shown(result.true_level)} | "
            f"{result.paid_shift:g} | {result.fit_cpu_s:.2f} |")  # fmt: skip


HEADER = [
    "| run | learnt level | each source (informative items) | true level | shift paid | fit CPU s |",
    "|---|---|---|---|---|---|",
]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.level_check", description=__doc__.splitlines()[0])
    p.add_argument("run_dirs", type=Path, nargs="+", help="finished learner runs")
    p.add_argument("--results", type=Path, help="also write the table here (markdown)")
    args = p.parse_args(argv)
    lines = list(HEADER)
    print("\n".join(HEADER))
    failed = 0
    for run_dir in args.run_dirs:
        try:
            lines.append(row(check(run_dir)))
        except (FileNotFoundError, ValueError, KeyError) as error:
            print(f"{run_dir}: {error}", file=sys.stderr)
            failed += 1
            continue
        print(lines[-1], flush=True)
    if args.results is not None:
        command = "python -m bench.learning.level_check " + " ".join(argv if argv is not None else sys.argv[1:])
        args.results.write_text("\n".join(["# The learnt survival shift against the true one", "", f"`{command}`",
                                           "", *lines, ""]))  # fmt: skip
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
