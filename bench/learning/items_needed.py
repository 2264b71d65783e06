"""How many items of one type its model needs to rank a run's later behaviour, replayed from the run's own answers.

The chooser judges a type by its model's validation gate, and a model is only as good as the items it was given:
in every Walker2d-v5 mix run the rating model had its first 8 items and ranked the agent's later segments
backwards (``diagnosis.md``, H9j). This replays a finished run offline (no oracle, no simulator but a random
rollout for demonstrations): a fresh model of the type, the learner's own trainer with the run's settings and seed,
is given the run's answers of that type one query at a time in the order they arrived, with a training round after
each (as the learner trains whenever its data changes), and each time its items reach one of the sizes N (whole
queries, so N is rounded up to one) it is scored on two sets of recorded segments of any type with their true
returns: those asked about right after its items (what the agent did next) and the run's last ones (where it
ended). The figure is Pearson's r between each segment's summed
reward and its true return, the reward being what the agent would be paid with that model alone (standardised,
plus the run's survival shift), as the learner's held-out per-segment correlation.

Run:  python -m bench.learning.items_needed runs/grid/Walker2d-v5/rating+clip/seed0 --type rating --sizes 8,32,75,300
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from protocol import FeedbackType, Query, Reply, Segment
from protocol.kinds import asked_items

if TYPE_CHECKING:
    from learner_client.reward.trainer import RewardTrainer

TEST_SEGMENTS = 200
"""Recorded segments in each test set: the learner's held-out correlation uses its latest 100."""


@dataclass(frozen=True)
class TestSegment:
    """A segment some query asked about, with the true return the learner recorded for it."""

    observations: np.ndarray
    actions: np.ndarray
    true_return: float
    order: int
    """Its query's place among the run's answered queries."""


@dataclass(frozen=True)
class SizeResult:
    items: int
    next_r: float | None
    last_r: float | None


def read_run(run_dir: Path) -> tuple[list[tuple[Query, Reply]], list[TestSegment]]:
    """The run's own answered queries in the order the answers arrived, and every segment of them whose true
    rewards the learner recorded (one read of its ``feedback.sqlite``)."""
    from learner_client.feedback.records import FeedbackStore, Origin

    store = FeedbackStore(run_dir / "feedback.sqlite")
    try:
        answered = [(a.query, a.reply) for a in store.answers() if a.origin is Origin.OWN]
        recordings = store.recordings()
    finally:
        store.close()
    segments = []
    for order, (query, _) in enumerate(answered):
        for item, side, segment in _asked_segments(query):
            recording = recordings.get((query.query_id, item, side))
            if recording is not None:
                segments.append(TestSegment(np.asarray(segment.observations), np.asarray(segment.actions),
                                            float(recording.true_rewards.sum()), order))  # fmt: skip
    return answered, segments


def _asked_segments(query: Query) -> Iterator[tuple[int, int, Segment]]:
    """(item, side, segment) of each segment a query asks about, keyed as the learner's recordings are (side 1:
    a pair's second; none for a demonstration's start states)."""
    for item, asked in enumerate(asked_items(query)):
        for side, segment in enumerate(asked if isinstance(asked, tuple) else (asked,)):
            if isinstance(segment, Segment):
                yield item, side, segment


def _pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 3 or a.std() < 1e-12 or b.std() < 1e-12:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def segment_correlation(
    trainer: RewardTrainer, segments: Sequence[TestSegment], shift: float, clip: bool
) -> float | None:
    """r between each segment's summed reward and its true return, the reward being what the agent would be paid
    with this model as its joint reward: standardised over these segments' steps, plus the run's survival shift
    (clipped at 0 if the run clipped it), as the learner's held-out correlation sums it. (Raw model outputs have
    an arbitrary level, and on an environment that ends on a fall a negative level alone ranks long segments,
    the good ones, last.)"""
    from learner_client.reward.joint import JointReward

    snapshot = trainer.joint_reward.snapshot
    if snapshot is None or not segments:
        return None
    observations = np.concatenate([s.observations for s in segments])
    actions = np.concatenate([s.actions for s in segments])
    joint = JointReward(shift=shift, clip=clip, gated=False)
    joint.publish(snapshot, observations, actions)
    per_step = joint(observations, actions, update=False)
    starts = np.cumsum([0, *(len(s.observations) for s in segments)])[:-1]
    return _pearson(np.add.reduceat(per_step, starts), np.array([s.true_return for s in segments]))


def replay(
    config: dict[str, Any], feedback_type: FeedbackType, answered: Sequence[tuple[Query, Reply]], sizes: Sequence[int]
) -> Iterator[tuple[RewardTrainer, int, int]]:
    """A fresh trainer of ``feedback_type`` alone fed the run's answers of it one query at a time, with a training
    round after each, as the learner trains whenever its data changes; yields, each time its items reach the next
    of ``sizes``, the trainer, its items (whole queries) and the place of its last query among ``answered``.

    Raises:
        ValueError: the run answered no query of the type, or its actions are discrete.
    """
    from learner_client.reward.joint import JointReward
    from learner_client.reward.model import FeatureEncoder, RewardNetConfig
    from learner_client.reward.trainer import RewardTrainer, TrainerConfig
    from learner_client.segments import random_rollout_from

    own = [(i, q, r) for i, (q, r) in enumerate(answered) if q.feedback_type is feedback_type]
    if not own:
        raise ValueError(f"the run answered no {feedback_type.value} query")
    first = next(s for _, q, _ in own for *_, s in _asked_segments(q))
    if np.asarray(first.actions).dtype.kind in "iu":
        raise ValueError("discrete actions: not replayed here")
    encoder = FeatureEncoder(np.asarray(first.observations).shape[1:], int(np.asarray(first.actions).shape[1]), None)
    pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def reference() -> tuple[np.ndarray, np.ndarray]:  # the encoder is fitted on what the items showed
        if not pairs:
            return np.zeros((0, encoder.obs_dim)), np.zeros((0, encoder.action_dim))
        return np.concatenate([o for o, _ in pairs]), np.concatenate([a for _, a in pairs])

    demonstrations = feedback_type is FeedbackType.DEMONSTRATION
    trainer = RewardTrainer(
        (feedback_type,), encoder, RewardNetConfig(hidden=tuple(config["reward_hidden"]), seed=config["seed"]),
        JointReward(), max_pairs=int(config["segment_length"]), reference=reference,
        random_rollout=random_rollout_from(config["env_id"], seed=config["seed"]) if demonstrations else None,
        config=TrainerConfig(round_seconds=float(config["reward_round_s"]), seed=int(config["seed"])),
    )  # fmt: skip
    wanted = sorted(set(sizes))
    for order, query, reply in own:
        trainer.add(query, reply)
        pairs.extend((np.asarray(s.observations), np.asarray(s.actions)) for *_, s in _asked_segments(query))
        trainer.train_round()
        items = len(trainer.datasets[feedback_type])
        while wanted and items >= wanted[0]:
            wanted.pop(0)
            yield trainer, items, order
        if not wanted:
            return


def measurements(run_dir: Path, feedback_type: FeedbackType, sizes: Sequence[int]) -> Iterator[SizeResult]:
    """Each size's model in turn, scored on the segments asked right after its items and on the run's last ones (a
    size beyond the run's items is left out)."""
    import torch

    torch.set_num_threads(1)
    config = json.loads((run_dir / "config.json").read_text())
    shift, clip = float(config["reward_shift"]), bool(config["reward_clip"])
    answered, segments = read_run(run_dir)
    last = segments[-TEST_SEGMENTS:]
    for trainer, items, last_query in replay(config, feedback_type, answered, sizes):
        following = [s for s in segments if s.order > last_query][:TEST_SEGMENTS]
        yield SizeResult(items, segment_correlation(trainer, following, shift, clip),
                         segment_correlation(trainer, last, shift, clip))  # fmt: skip


def measure(run_dir: Path, feedback_type: FeedbackType, sizes: Sequence[int]) -> list[SizeResult]:
    """``measurements``, all of them."""
    return list(measurements(run_dir, feedback_type, sizes))


def _shown(r: float | None) -> str:
    return "-" if r is None else f"{r:.2f}"


def row(result: SizeResult) -> str:
    return f"| {result.items} | {_shown(result.next_r)} | {_shown(result.last_r)} |"


def markdown(run_dir: Path, feedback_type: FeedbackType, results: Sequence[SizeResult], command: str) -> str:
    lines = [
        f"# How many {feedback_type.value} items its model needs: `{run_dir}`",
        "",
        f"`{command}`: a fresh model of the type trained on the run's first N items (whole queries); r per segment",
        "between the summed reward the agent would be paid with that model alone (standardised, plus the run's",
        f"survival shift) and the true return, on the {TEST_SEGMENTS} segments asked right after those items and on",
        "the run's last ones.",
        "",
        "| items | r, the segments asked next | r, the run's last segments |",
        "|---|---|---|",
        *(row(r) for r in results),
        "",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.items_needed", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path, help="a finished learner run (its feedback.sqlite and config.json)")
    p.add_argument("--type", required=True, choices=[t.value for t in FeedbackType], help="the type to replay")
    p.add_argument("--sizes", default="8,32,75,300", help="comma-separated item counts")
    p.add_argument("--results", type=Path, help="also write the table here (markdown)")
    args = p.parse_args(argv)
    try:
        sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    except ValueError:
        p.error(f"--sizes takes whole numbers, got {args.sizes!r}")
    if not sizes or min(sizes) < 1:
        p.error("--sizes need at least one count of 1 or more")
    if not (args.run_dir / "feedback.sqlite").is_file() or not (args.run_dir / "config.json").is_file():
        print(f"{args.run_dir}: no feedback.sqlite and config.json (not a learner run)", file=sys.stderr)
        return 2
    feedback_type = FeedbackType(args.type)
    results = []
    try:
        for result in measurements(args.run_dir, feedback_type, sizes):  # each row as it comes: a replay takes minutes
            print(row(result), flush=True)
            results.append(result)
    except ValueError as error:
        print(f"{args.run_dir}: {error}", file=sys.stderr)
        return 2
    command = "python -m bench.learning.items_needed " + " ".join(argv if argv is not None else sys.argv[1:])
    text = markdown(args.run_dir, feedback_type, results, command)
    print(text)
    if args.results is not None:
        args.results.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
