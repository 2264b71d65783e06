"""Learning curves on Hopper-v5 with PPO: the true reward, each single feedback type, and the mix.

Every configuration runs with the same seeds and steps, one ``learner-client`` process at a time,
each against a fresh ``oracle-server`` (the shipped Hopper experts, or those of ``--expert-dir``; its
rating window and clusters move with what it is asked, so a shared one would make runs depend on
their order; only the calibration set, which depends on the experts alone, is reused from a cache):

- ``true``: PPO on the environment's reward (also the speed baseline);
- one run per feedback type, the whole budget on that type;
- ``mix``: all six types, the next type chosen by uncertainty on a common scale.

Targets (issue 4): the best single type reaches >= 80 % of the true-reward return at equal steps,
the mix >= the best single type, and the mix's env-steps/s >= 0.7x the true-reward run's (same
seed, same machine, one after the other). Writes ``<out>.json``, ``<out>.md`` and ``<out>.png``.

Run:  python bench/rlhf_curve.py --timesteps 200000 --seeds 0,1
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.calibration_cache import keep_calibration, seed_calibration
from learner_client.plots import plot_runs, read_progress
from network.processes import oracle_command, spawn, stop_and_report, wait_until_answering
from network.zenoh_config import free_port
from protocol import FeedbackType

CONFIGS: dict[str, list[str]] = {  # true and mix first, one after the other: their speed is compared
    "true": ["--reward", "true"],
    "mix": ["--types", "all", "--type-choice", "uncertainty"],
    **{t.value: ["--types", t.value] for t in FeedbackType},
}


def start_oracle(args: argparse.Namespace, run_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    """A fresh oracle for one run, with the calibration copied from the bench's cache."""
    port = free_port()
    state_dir = run_dir / "oracle_state"
    cache = args.runs_dir / "calibration_cache"
    seed_calibration(cache, state_dir, args.env)
    command = oracle_command(
        args.env, port=port, answerer_id="bench-oracle", expert_dir=args.expert_dir, state_dir=state_dir
    )
    server = spawn(command, log_path=run_dir / "oracle.log")
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        wait_until_answering(endpoint, args.env, process=server)
    except BaseException:
        stop_and_report(server, "the oracle")
        raise
    keep_calibration(cache, state_dir, args.env)
    return server, endpoint


def run_config(name: str, seed: int, args: argparse.Namespace) -> dict[str, object]:
    run_dir = args.runs_dir / f"{name}_seed{seed}"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a finished run would "resume" with nothing left to do
    server, endpoint = start_oracle(args, run_dir) if name != "true" else (None, "")
    command = [
        sys.executable, "-m", "learner_client.cli", "--env", args.env, "--timesteps", str(args.timesteps),
        "--seed", str(seed), "--budget", str(args.budget), "--run-dir", str(run_dir), "--no-progress",
        *(["--connect", endpoint] if endpoint else []), *CONFIGS[name],
    ]  # fmt: skip
    started = time.perf_counter()
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=args.run_timeout)
    finally:
        if server is not None:
            stop_and_report(server, "the oracle")
    if result.returncode != 0:
        print(result.stdout[-3000:], result.stderr[-3000:], file=sys.stderr)
        raise RuntimeError(f"{name} seed {seed} exited with {result.returncode}")
    summary: dict[str, object] = json.loads((run_dir / "summary.json").read_text())
    print(f"  {name:24s} seed {seed}: return {summary['final_return']}, {summary['steps_per_s']:.0f} steps/s, "
          f"{time.perf_counter() - started:.0f} s", flush=True)  # fmt: skip
    return summary


def final_return(run_dir: Path, share: float = 0.1) -> float:
    """Mean logged true episode return over the last ``share`` of the run's rollouts."""
    values = read_progress(run_dir, ["rollout/ep_rew_mean"])["rollout/ep_rew_mean"]
    values = values[np.isfinite(values)]
    tail = values[-max(1, int(len(values) * share)) :]
    return float(tail.mean()) if len(tail) else float("nan")


def report(results: dict[str, list[dict[str, object]]], runs_dir: Path, args: argparse.Namespace) -> str:
    rows = ["| config | final return (mean ± std over seeds) | / true | steps/s | reward r (step) | items asked |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    returns = {name: [final_return(runs_dir / f"{name}_seed{s}") for s in args.seeds] for name in results}
    if "true" not in returns:
        return "(no true-reward run to compare with)"
    true_mean = float(np.mean(returns["true"]))
    for name, summaries in results.items():
        r = np.array(returns[name])
        speed = np.mean([float(s["steps_per_s"]) for s in summaries])  # type: ignore[arg-type]
        corr = [float(s["reward_correlation"].get("step", np.nan)) for s in summaries if s["reward_correlation"]]  # type: ignore[union-attr]
        items = np.mean([float(s["asked_items"]) for s in summaries])  # type: ignore[arg-type]
        rows.append(
            f"| {name} | {r.mean():.0f} ± {r.std():.0f} | {r.mean() / true_mean:.2f} | {speed:.0f} | "
            + (f"{np.mean(corr):.2f}" if corr else "-")
            + f" | {items:.0f} |"
        )
    singles = {t.value: float(np.mean(returns[t.value])) for t in FeedbackType if t.value in returns}
    if not singles or "mix" not in returns:
        return "\n".join(rows)
    best = max(singles, key=lambda t: singles[t])
    mix = float(np.mean(returns["mix"]))
    speed_ratio = np.mean(
        [
            float(m["steps_per_s"]) / float(t["steps_per_s"])
            for m, t in zip(results["mix"], results["true"], strict=True)
        ]  # type: ignore[arg-type]
    )
    rows += [
        "",
        f"- best single type: **{best}**, {singles[best] / true_mean:.2f}x the true-reward return (target >= 0.8)",
        f"- mix: {mix / true_mean:.2f}x the true-reward return, "
        f"{mix / singles[best]:.2f}x the best single type (target >= 1.0)",
        f"- mix env-steps/s / true-reward env-steps/s: {speed_ratio:.2f} (target >= 0.7)",
    ]
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument(
        "--expert-dir", type=Path, default=None, help="experts to use instead of the shipped ones (oracle default)"
    )
    parser.add_argument("--timesteps", type=int, default=200_000)
    parser.add_argument("--budget", type=int, default=1000)
    parser.add_argument("--seeds", type=lambda s: [int(v) for v in s.split(",")], default=[0, 1])
    parser.add_argument("--configs", type=lambda s: s.split(","), default=list(CONFIGS))
    parser.add_argument("--out", type=Path, default=Path("bench/results/rlhf_curve"))
    parser.add_argument("--runs-dir", type=Path, default=Path("runs/rlhf_curve"))
    parser.add_argument("--run-timeout", type=float, default=3600.0, help="seconds one run may take")
    args = parser.parse_args()

    results: dict[str, list[dict[str, object]]] = {name: [] for name in args.configs}
    started = time.perf_counter()
    for seed in args.seeds:  # seed-major: a cut-short bench still has every config for the first seeds
        print(f"seed {seed}", flush=True)
        for name in args.configs:
            results[name].append(run_config(name, seed, args))
    command_line = "python bench/rlhf_curve.py " + " ".join(sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command_line, "results": results}, indent=2))
    table = report(results, args.runs_dir, args)
    header = (
        f"# RLHF learning curves: {args.env}, PPO, {args.timesteps:,} steps, "
        f"seeds {args.seeds}, budget {args.budget}\n\n"
        f"Command: `{command_line}` ({(time.perf_counter() - started) / 60:.0f} min). Final return: mean logged true "
        "episode return over the last 10 % of rollouts.\n\n"
    )
    args.out.with_suffix(".md").write_text(header + table + "\n")
    plot_runs(
        {name: args.runs_dir / f"{name}_seed{args.seeds[0]}" for name in args.configs},
        args.out.with_suffix(".png"),
        f"{args.env}, PPO, seed {args.seeds[0]}",
    )
    print(header + table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
