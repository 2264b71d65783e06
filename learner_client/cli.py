"""``learner-client --env Walker2d-v5``: train an SB3 agent from feedback it asks for over Zenoh.

Start an answerer first (``oracle-server --env Walker2d-v5 --listen tcp/127.0.0.1:7447``, or the
labelling front-end), then point the learner at it with ``--connect``. ``--reward true`` runs the
same agent on the environment's own reward (the baseline; no feedback is asked).
``learner-client export --run-dir D --out DIR`` writes the run's labelled data as Parquet (docs/data.md);
``learner-client evaluate --run-dir D`` plays the run's final policy on the true reward.
SIGTERM or Ctrl-C ends a run in order: a checkpoint, the summary, exit code 0; the same command resumes it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from common import settings
from learner_client.agent.stopping import StoppedEarly, StopRequest
from learner_client.config import LearnerConfig
from simulation.registry import spec_of


def parser() -> argparse.ArgumentParser:
    """The options of ``LearnerConfig``, one per field, with its default and its docstring as help."""
    also = "also: learner-client export --help, learner-client evaluate --help"
    p = argparse.ArgumentParser(prog="learner-client", description=__doc__.splitlines()[0], epilog=also)
    settings.add_config_option(p)
    settings.add_options(p, LearnerConfig)
    return p


def config_from(argv: Sequence[str] | None) -> LearnerConfig:
    """The configuration of a command line: dataclass defaults, then ``--config FILE``, then options."""
    _, values = settings.parse_args(parser(), LearnerConfig, argv)
    config: LearnerConfig = settings.build(LearnerConfig, values)
    return config


def export_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(
        prog="learner-client export",
        description="write a run's labelled data as Parquet: one table per feedback type, segments.parquet, "
        "queries.parquet, answerers.parquet and run.parquet (docs/data.md)",
    )
    p.add_argument("--run-dir", type=Path, required=True, help="the learner's run directory")
    p.add_argument("--out", type=Path, required=True, help="directory of the Parquet files (created)")
    p.add_argument("--no-replay", dest="replay", action="store_false",
                   help="do not replay the segments the learner did not record (demonstrations, corrections, "
                   "older runs) for their true rewards and next observations")  # fmt: skip
    p.add_argument("--gamma", type=float, default=None,
                   help="discount of the true discounted returns (default: the oracle's, from its status, else the "
                   "environment's expert recipe)")  # fmt: skip
    args = p.parse_args(argv)
    from learner_client.dataset.export import export_run  # imports the simulators: after argument errors

    try:
        summary = export_run(args.run_dir, args.out, replay=args.replay, gamma=args.gamma)
    except (FileNotFoundError, ValueError) as error:
        print(f"learner-client export: {error}", file=sys.stderr)
        return 2
    print(summary.describe())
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
    from learner_client.agent.evaluation import evaluate_run  # imports SB3: after argument errors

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
    try:
        config = config_from(argv)
        spec_of(config.env_id)  # an unknown id: one line, before torch and SB3 are imported
    except ValueError as error:  # a field's own check, or an unknown environment
        print(f"learner-client: {error}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    with StopRequest().installed() as stop:  # from here on SIGTERM and SIGINT end the run in order
        try:
            with stop.interrupting():  # nothing to save yet: a signal ends the command at once
                from learner_client.agent.resume import check_resume
                from learner_client.agent.run import run_learner  # imports torch and SB3: after argument errors
                from learner_client.feedback.process import validate
        except StoppedEarly:
            print(f"learner-client: stopped by {stop.describe()} before the run started", file=sys.stderr)
            return 0
        try:
            validate(config)
            check_resume(config)  # run_learner checks again; here a refusal is one line and exit code 2
        except ValueError as error:
            print(f"learner-client: {error}", file=sys.stderr)
            return 2
        summary = run_learner(config, stop)
        print(summary.describe())
        print(f"summary: {config.run_dir / 'summary.json'}; logs (TensorBoard, CSV): {config.run_dir / 'logs'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
