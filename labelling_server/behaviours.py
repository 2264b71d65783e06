"""The behaviours people choose among for demonstrations and corrections on continuous control.

An environment's experts are often alike (Hopper's two SAC experts hop the same way), so a choice
among them asks a person to tell apart clips that look the same. People choose instead among
policies of visibly different quality: the checkpoints of one training run nearest a third and two
thirds of its training, the run's final expert, and random actions. The page labels each with what
it is ("checkpoint at 28 % of training (100,000 of 352,112 steps)"): the steps come from the
checkpoint's name (``seed1_step_000100000``, ``ppo_seed0_000002048``) and the run's length from
``evaluation.json`` beside the experts (what ``oracle-train-experts`` records), when there is one.
Without checkpoints, every expert and random actions are offered, as before.

The world rolls out its experts and random actions; checkpoints are rolled out by the labelling
server itself (``labelling_server.rollouts``), since the world loads them for calibration only.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from experts.loading import ExpertFiles, expert_name

log = logging.getLogger(__name__)

TRAINING_FRACTIONS = (1 / 3, 2 / 3)
"""Where in its run's training each checkpoint shown is chosen (the nearest checkpoint to each)."""
_CHECKPOINT_NAME = re.compile(r"^(?P<run>.+?)_(?:step_)?(?P<steps>\d+)$")


@dataclass(frozen=True)
class Behaviour:
    """One policy people may choose the behaviour of.

    Attributes:
        label: what the page says it is.
        checkpoint: a checkpoint the labelling server rolls out itself, or None.
        expert: the index of a world expert (``World.info.expert_names``), or None.
            Neither: random actions.
    """

    label: str
    checkpoint: Path | None = None
    expert: int | None = None


@dataclass(frozen=True)
class _Checkpoint:
    path: Path
    run: str
    steps: int


def _checkpoint(path: Path) -> _Checkpoint | None:
    match = _CHECKPOINT_NAME.match(expert_name(path))
    return None if match is None else _Checkpoint(path, match["run"], int(match["steps"]))


def _same_run(expert: str, run: str) -> bool:
    """``sac_seed1`` is the final policy of run ``seed1``; ``ppo_seed0`` that of ``ppo_seed0``."""
    return expert == run or expert.endswith("_" + run) or run.endswith("_" + expert)


def training_steps(env_dir: Path, run: str) -> int | None:
    """The steps run ``run`` trained for, from ``evaluation.json`` (None when it does not say)."""
    try:
        record = json.loads((env_dir / "evaluation.json").read_text())
        for name, expert in record.get("experts", {}).items():
            if _same_run(name, run) or _same_run(run, name):
                steps = expert.get("timesteps")
                return int(steps) if isinstance(steps, int | float) and steps > 0 else None
    except (OSError, ValueError, AttributeError):
        pass
    return None


def _percent(steps: int, total: int | None) -> str:
    if total is None:
        return f"after {steps:,} training steps"
    return f"at {100 * steps / total:.0f} % of training ({steps:,} of {total:,} steps)"


def choose_behaviours(expert_dir: Path | None, env_id: str, expert_names: Sequence[str]) -> tuple[Behaviour, ...]:
    """The behaviours offered for an environment, weakest first (the page shuffles them).

    Args:
        expert_dir: where the world's experts lie (``WorldConfig.expert_dir``).
        env_id: the environment.
        expert_names: the world's experts, by index.
    """
    random = Behaviour("random actions")
    files = ExpertFiles.find(expert_dir, env_id)
    runs: dict[str, list[_Checkpoint]] = {}
    for checkpoint in filter(None, map(_checkpoint, files.checkpoints)):
        runs.setdefault(checkpoint.run, []).append(checkpoint)

    def final(run: str) -> int | None:
        return next((i for i, name in enumerate(expert_names) if _same_run(name, run)), None)

    if not runs or all(final(run) is None for run in runs):
        return (random, *(Behaviour(f"expert {name}", expert=i) for i, name in enumerate(expert_names)))
    run = min(runs, key=lambda r: (final(r) is None, -len(runs[r]), r))  # the longest run with its expert
    expert = final(run)
    assert expert is not None
    total = training_steps(expert_dir / env_id, run) if expert_dir is not None else None
    # Without a record, the last checkpoint is taken for the end of training (it often is the final
    # expert, saved twice): a behaviour is not offered twice.
    scale = total or max(c.steps for c in runs[run])
    left = sorted((c for c in runs[run] if c.steps < 0.99 * scale), key=lambda c: c.steps)
    chosen: list[_Checkpoint] = []
    for fraction in TRAINING_FRACTIONS:
        if left:
            nearest = min(left, key=lambda c: abs(c.steps / scale - fraction))
            chosen.append(nearest)
            left.remove(nearest)
    behaviours = [random]
    behaviours += [Behaviour(f"checkpoint {_percent(c.steps, total)}", checkpoint=c.path)
                   for c in sorted(chosen, key=lambda c: c.steps)]  # fmt: skip
    ending = f"100 % of training, {total:,} steps" if total else "the end of its training"
    behaviours.append(Behaviour(f"final expert {expert_names[expert]} ({ending})", expert=expert))
    return tuple(behaviours)
