"""``learner-demo``: the whole system on Walker2d-v5, end to end, in a few minutes.

1. Experts: ``--expert-dir``, else the shipped ones of the environment; without any, a small
   PPO expert is trained into ``demo_experts/`` first (a few minutes, with a progress bar).
2. ``oracle-server --env Walker2d-v5`` starts as its own process on a free loopback port.
3. ``learner-client`` trains PPO against reward models learned from the six feedback types
   it asks the oracle for (uncertainty-driven type choice, a small budget).
4. The same PPO on the true reward, same seed and steps: the baseline.
5. A summary of both, and a plot of their learning curves.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from experts.training import add_demo_expert_arguments, demo_experts
from learner_client.agent.run import run_learner
from learner_client.agent.stopping import StopRequest
from learner_client.config import LearnerConfig, RewardSource
from learner_client.plots import plot_runs
from network.processes import oracle_command, spawn, stop_and_report, wait_until_answering
from network.zenoh_config import free_port


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="learner-demo", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    parser.add_argument("--env", default="Walker2d-v5", help="environment id")
    add_demo_expert_arguments(parser)
    parser.add_argument("--timesteps", type=int, default=60_000, help="environment steps of each of the two runs")
    parser.add_argument("--budget", type=int, default=300, help="feedback items the learned run asks for")
    parser.add_argument("--run-dir", type=Path, default=Path("runs/demo"), help="both runs, oracle state, plot")
    parser.add_argument("--seed", type=int, default=0, help="seed of both runs")
    args = parser.parse_args(argv)
    args.expert_dir = demo_experts(args.env, args.expert_dir, train_steps=args.train_steps)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    command = oracle_command(
        args.env,
        port=port,
        answerer_id="demo-oracle",
        expert_dir=args.expert_dir,
        state_dir=args.run_dir / "oracle_state",
    )
    print("starting the oracle:", " ".join(command[2:]))
    server = spawn(command)
    try:
        wait_until_answering(endpoint, args.env, process=server)
        learned = LearnerConfig(
            env_id=args.env,
            total_timesteps=args.timesteps,
            seed=args.seed,
            budget=args.budget,
            run_dir=args.run_dir / "learned",
            connect=(endpoint,),
        )
        with StopRequest().installed() as stop:  # Ctrl-C ends a run in order, and the demo with it
            print(f"\nlearner: PPO on {args.env} from feedback of all six types, {args.budget} items")
            learned_summary = run_learner(learned, stop)
            if not stop.requested:
                print("\nbaseline: the same PPO on the true reward")
                true_summary = run_learner(replace(learned, reward=RewardSource.TRUE, run_dir=args.run_dir / "true"),
                                           stop)  # fmt: skip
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
    print("\n" + learned_summary.describe())
    print(true_summary.describe())
    if learned_summary.final_return is not None and true_summary.final_return:
        return_ratio = learned_summary.final_return / true_summary.final_return
        speed_ratio = learned_summary.steps_per_s / true_summary.steps_per_s
        print(f"\nlearned-reward return / true-reward return: {return_ratio:.2f}; steps/s ratio: {speed_ratio:.2f}")
        if return_ratio < 0.5:
            print("the learned reward taught less than half of what the true reward did in this run: see the per-type "
                  "correlations and validation qualities above, and bench/results/learning/diagnosis.md")  # fmt: skip
    print(f"plot: {plot}")
    return 0 if stopped else 1


if __name__ == "__main__":
    sys.exit(main())
