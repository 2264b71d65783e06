"""``learner-client --env Walker2d-v5``: train an SB3 agent from feedback it asks for over Zenoh.

Start an answerer first (``oracle-server --env Walker2d-v5 --listen tcp/127.0.0.1:7447``, or the
labelling front-end), then point the learner at it with ``--connect``. ``--reward true`` runs the
same agent on the environment's own reward (the baseline; no feedback is asked).
``learner-client export --run-dir D --out F`` writes the run's answered queries as a dataset;
``learner-client evaluate --run-dir D`` plays the run's final policy on the true reward.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from learner_client.config import LearnerConfig, RewardSource, ScheduleKind
from learner_client.joint_reward import Combination
from learner_client.selection import SegmentChoice, TypeChoice
from protocol import FeedbackType


def _types(text: str) -> tuple[FeedbackType, ...]:
    if text == "all":
        return tuple(FeedbackType)
    try:
        return tuple(dict.fromkeys(FeedbackType(t.strip()) for t in text.split(",") if t.strip()))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"{error}; types are {', '.join(t.value for t in FeedbackType)}") from None


def _weights(text: str) -> dict[FeedbackType, float]:
    weights: dict[FeedbackType, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        try:
            weights[FeedbackType(name.strip())] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected type=weight pairs like rating=2,comparison=1, got {part!r}"
            ) from None
    return weights


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v.strip())


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="learner-client", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    d = LearnerConfig()
    p.add_argument("--env", default=d.env_id)
    p.add_argument("--algorithm", choices=("ppo", "sac"), default=d.algorithm)
    p.add_argument("--timesteps", type=int, default=d.total_timesteps)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--run-dir", type=Path, default=d.run_dir, help="log, checkpoints, feedback database")
    p.add_argument("--reward", choices=[r.value for r in RewardSource], default=d.reward.value)
    p.add_argument("--types", type=_types, default=d.feedback_types, help="comma-separated feedback types, or all")
    p.add_argument("--budget", type=int, default=d.budget, help="feedback items over the run")
    p.add_argument("--initial-fraction", type=float, default=d.initial_fraction, help="share asked at the start")
    p.add_argument("--schedule", choices=[s.value for s in ScheduleKind], default=d.schedule.value)
    p.add_argument("--items-per-query", type=int, default=d.items_per_query)
    p.add_argument("--type-choice", choices=[c.value for c in TypeChoice], default=d.type_choice.value)
    p.add_argument("--type-mix", type=_weights, default={}, help="weights for --type-choice mix: rating=2,comparison=1")
    p.add_argument("--type-costs", type=_weights, default={}, help="costs for --type-choice uncertainty")
    p.add_argument("--segment-choice", choices=[c.value for c in SegmentChoice], default=d.segment_choice.value)
    p.add_argument("--combination", choices=[c.value for c in Combination], default=d.combination.value)
    p.add_argument("--no-gating", action="store_true",
                   help="do not weigh types by how well each explains the feedback it did not train on")  # fmt: skip
    p.add_argument("--reward-shift", type=float, default=d.reward_shift,
                   help="added to the standardised joint reward, then clipped at 0 (0: off)")  # fmt: skip
    p.add_argument("--segment-length", type=int, default=d.segment_length)
    p.add_argument("--n-envs", type=int, default=d.n_envs)
    p.add_argument("--max-in-flight", type=int, default=d.max_in_flight)
    p.add_argument("--query-timeout", type=float, default=d.query_timeout_s, help="seconds (raise it for people)")
    p.add_argument("--share-feedback", action="store_true", help="also learn from other learners' feedback")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    p.add_argument("--namespace", default=d.namespace)
    p.add_argument("--reward-hidden", type=_ints, default=d.reward_hidden, help="hidden widths of the reward MLPs")
    p.add_argument("--reward-round-seconds", type=float, default=d.reward_round_s)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from(args: argparse.Namespace) -> LearnerConfig:
    return LearnerConfig(
        env_id=args.env,
        algorithm=args.algorithm,
        total_timesteps=args.timesteps,
        seed=args.seed,
        run_dir=args.run_dir,
        reward=RewardSource(args.reward),
        feedback_types=args.types,
        budget=args.budget,
        initial_fraction=args.initial_fraction,
        schedule=ScheduleKind(args.schedule),
        items_per_query=args.items_per_query,
        type_choice=TypeChoice(args.type_choice),
        type_mix=args.type_mix,
        type_costs=args.type_costs,
        segment_choice=SegmentChoice(args.segment_choice),
        combination=Combination(args.combination),
        gate_by_validation=not args.no_gating,
        reward_shift=args.reward_shift,
        segment_length=args.segment_length,
        n_envs=args.n_envs,
        max_in_flight=args.max_in_flight,
        query_timeout_s=args.query_timeout,
        share_feedback=args.share_feedback,
        connect=tuple(args.connect),
        listen=tuple(args.listen),
        namespace=args.namespace,
        reward_hidden=args.reward_hidden,
        reward_round_s=args.reward_round_seconds,
        checkpoint_every=args.checkpoint_every,
        progress_bar=not args.no_progress,
    )


def export_main(argv: Sequence[str]) -> int:
    from learner_client.records import FeedbackStore

    p = argparse.ArgumentParser(prog="learner-client export", description="write a run's feedback as a dataset")
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="file of msgpack FeedbackRecord messages")
    args = p.parse_args(argv)
    db = args.run_dir / "feedback.sqlite"
    if not db.is_file():
        print(f"learner-client export: no feedback database at {db}", file=sys.stderr)
        return 2
    store = FeedbackStore(db)
    try:
        n = store.export(args.out)
    finally:
        store.close()
    print(f"wrote {n} feedback records to {args.out}")
    return 0


def evaluate_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="learner-client evaluate",
        description="play a run's final policy on the true reward and write evaluation.json beside it",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy's mean/mode")
    args = p.parse_args(argv)
    from learner_client.evaluation import evaluate_run  # imports SB3: after argument errors

    try:
        result = evaluate_run(args.run_dir, args.episodes, deterministic=not args.stochastic)
    except (FileNotFoundError, ValueError) as error:
        print(f"learner-client evaluate: {error}", file=sys.stderr)
        return 2
    print(result.describe())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["export"]:
        return export_main(argv[1:])
    if argv[:1] == ["evaluate"]:
        return evaluate_main(argv[1:])
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from learner_client.run import run_learner  # imports torch and SB3: after argument errors

    config = config_from(args)
    if config.reward is RewardSource.LEARNED and not config.connect and not config.listen:
        print("learner-client: give --connect (or --listen) for the answerers, or use --reward true", file=sys.stderr)
        return 2
    from learner_client.feedback_process import validate

    try:
        validate(config)
    except ValueError as error:
        print(f"learner-client: {error}", file=sys.stderr)
        return 2
    summary = run_learner(config)
    print(summary.describe())
    print(f"summary: {config.run_dir / 'summary.json'}; logs (TensorBoard, CSV): {config.run_dir / 'logs'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
