"""``learner-demo``: the whole system on Walker2d-v5, end to end, in a few minutes.

1. Experts: ``--expert-dir``, else the shipped ones of the environment; without any, a small
   PPO expert is trained into ``demo_experts/`` first (a few minutes, with a progress bar).
2. ``oracle-server --env Walker2d-v5`` starts as its own process on a free loopback port.
3. ``learner-client`` trains PPO against reward models learned from the six feedback types
   it asks the oracle for (uncertainty-driven type choice, a small budget).
4. The same PPO on the true reward, same seed and steps: the baseline.
5. A summary of both beside the experts' and random actions' returns, and a plot of their learning curves.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from experts.loading import ExpertFiles
from experts.model_card import ensemble_and_paper_means
from experts.training import add_demo_expert_arguments, demo_experts
from learner_client.agent.resume import ChangedSettingsError, check_resume
from learner_client.agent.run import RunSummary, run_learner
from learner_client.agent.stopping import StopRequest
from learner_client.config import LearnerConfig, RewardSource
from learner_client.plots import plot_runs
from network.processes import oracle_command, spawn, stop_and_report, wait_until_answering
from network.zenoh_config import default_config_file, free_port

REFERENCE_EPISODES = 5
"""Episodes of random actions (and of each expert) played when the experts' ``evaluation.json`` has no scores."""
REFERENCE_SEED = 10_000
"""Their first episode's seed (``oracle-train-experts`` evaluates from the same)."""


@dataclass(frozen=True)
class ReferenceReturns:
    """Undiscounted episode returns on the true reward to read the agents' beside (None: unknown).

    Attributes:
        expert: the experts' mean return; ``expert_source`` says whose and over which episodes.
        random: uniformly random actions' mean return; ``random_source`` likewise.
    """

    expert: float | None
    expert_source: str
    random: float | None
    random_source: str


def reference_returns(env_id: str, expert_dir: Path | None, episodes: int = REFERENCE_EPISODES) -> ReferenceReturns:
    """The experts' and random actions' returns: from the experts' ``evaluation.json`` (what
    ``oracle-train-experts`` measured and ``oracle-model-card`` shows) where it has them, else
    ``episodes`` played now (deterministic expert actions)."""
    from experts.train import evaluate  # imports SB3 and the simulators

    record_path = None if expert_dir is None else expert_dir / env_id / "evaluation.json"
    record = json.loads(record_path.read_text()) if record_path is not None and record_path.is_file() else {}
    expert, expert_source = None, "no expert"
    if record.get("kept"):
        expert, _ = ensemble_and_paper_means(record)
        expert_source = (f"{len(record['kept'])} experts' mean, {record['episodes']} deterministic episodes each, "
                         f"from {record_path}")  # fmt: skip
    else:
        experts = ExpertFiles.find(expert_dir, env_id).experts
        if experts:
            means = [evaluate(path, env_id, episodes, seed=REFERENCE_SEED).mean for path in experts]
            expert = statistics.fmean(means)
            expert_source = f"{len(experts)} experts' mean, {episodes} deterministic episodes each, played now"
    if record.get("random"):
        scores = record["random"]
        random, random_source = float(scores["mean"]), f"{len(scores['returns'])} episodes, from {record_path}"
    else:
        random = evaluate(None, env_id, episodes, seed=REFERENCE_SEED).mean
        random_source = f"{episodes} episodes, played now"
    return ReferenceReturns(expert, expert_source, random, random_source)


def summary_text(env_id: str, learned: RunSummary, true: RunSummary | None, references: ReferenceReturns) -> str:
    """The demo's closing summary: both runs, then their returns beside the experts' and random actions'."""
    lines = ["", learned.describe()]
    if true is not None:
        lines.append(true.describe())
    rows = [
        ("agent on the learned reward", learned.final_return, "its true return, last 20 training episodes"),
        *([("agent on the true reward", true.final_return, "last 20 training episodes")] if true is not None else []),
        ("expert", references.expert, references.expert_source),
        ("random actions", references.random, references.random_source),
    ]
    width = max(len(name) for name, _, _ in rows)
    lines += ["", f"returns on {env_id} (true reward, undiscounted, per episode):"]
    for name, value, source in rows:
        shown = f"{value:>10,.1f}" if value is not None else f"{'n/a':>10}"
        lines.append(f"  {name:<{width}} {shown}  ({source})")
    if true is not None and learned.final_return is not None and true.final_return:
        return_ratio = learned.final_return / true.final_return
        speed_ratio = (f"{learned.steps_per_s / true.steps_per_s:.2f}" if learned.steps_per_s and true.steps_per_s
                       else "n/a (a run had already finished here: remove its directory to time it again)")  # fmt: skip
        lines.append(f"\nlearned-reward return / true-reward return: {return_ratio:.2f}; steps/s ratio: {speed_ratio}")
        if return_ratio < 0.5:
            lines.append("the learned reward taught less than half of what the true reward did in this run: see the "
                         "per-type correlations and validation qualities above, and "
                         "bench/results/learning/diagnosis.md")  # fmt: skip
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="learner-demo", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    parser.add_argument("--env", default="Walker2d-v5", help="environment id")
    add_demo_expert_arguments(parser)
    parser.add_argument("--timesteps", type=int, default=60_000, help="environment steps of each of the two runs")
    parser.add_argument("--budget", type=int, default=300, help="feedback items the learned run asks for")
    parser.add_argument("--run-dir", type=Path, default=Path("runs/demo"), help="both runs, oracle state, plot")
    parser.add_argument("--seed", type=int, default=0, help="seed of both runs")
    parser.add_argument("--zenoh-config", type=Path, default=default_config_file(), metavar="FILE",
                        help="Zenoh's own JSON5 configuration for the oracle and the learner (default: $ZENOH_CONFIG); "
                        "the demo's own loopback endpoints apply on top")  # fmt: skip
    args = parser.parse_args(argv)
    args.expert_dir = demo_experts(args.env, args.expert_dir, train_steps=args.train_steps)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    learned = LearnerConfig(
        env_id=args.env,
        total_timesteps=args.timesteps,
        seed=args.seed,
        budget=args.budget,
        run_dir=args.run_dir / "learned",
        connect=(endpoint,),
        zenoh_config=args.zenoh_config,
    )
    true = replace(learned, reward=RewardSource.TRUE, run_dir=args.run_dir / "true")
    try:  # before the oracle starts: a run directory from another version's defaults is refused at once
        for config in (learned, true):
            check_resume(config)
    except ChangedSettingsError as error:  # the demo has no --config: a fresh directory is the way on
        changed = "; ".join(change.describe() for change in error.changes)
        print(f"learner-demo: {error.run_dir} holds a run with other settings ({changed}): remove {args.run_dir}, "
              "or pass another --run-dir", file=sys.stderr)  # fmt: skip
        return 2
    command = oracle_command(
        args.env,
        port=port,
        answerer_id="demo-oracle",
        expert_dir=args.expert_dir,
        state_dir=args.run_dir / "oracle_state",
        extra=["--zenoh-config", str(args.zenoh_config)] if args.zenoh_config else [],
    )
    print("starting the oracle:", " ".join(command[2:]))
    server = spawn(command)
    try:
        wait_until_answering(endpoint, args.env, process=server)
        with StopRequest().installed() as stop:  # Ctrl-C ends a run in order, and the demo with it
            print(f"\nlearner: PPO on {args.env} from feedback of all six types, {args.budget} items")
            learned_summary = run_learner(learned, stop)
            if not stop.requested:
                print("\nbaseline: the same PPO on the true reward")
                true_summary = run_learner(true, stop)
    finally:
        stopped = stop_and_report(server, "the oracle")
    if stop.requested:
        print(f"\nstopped by {stop.describe()}: the same command resumes the runs")
        return 0 if stopped else 1
    plot = plot_runs(
        {"learned (6 types)": learned.run_dir, "true reward": args.run_dir / "true"},
        args.run_dir / "learning_curves.png",
        f"{args.env}, PPO, {args.timesteps:,} steps",
    )
    print(summary_text(args.env, learned_summary, true_summary, reference_returns(args.env, args.expert_dir)))
    print(f"plot: {plot}")
    return 0 if stopped else 1


if __name__ == "__main__":
    sys.exit(main())
