"""``oracle-train-experts --env Hopper-v5``: train, evaluate and keep an expert ensemble.

For each seed: PPO (or SAC) with the environment's recipe (``data/expert_hyperparams.toml``),
checkpoints of rising quality along the way (the calibration set samples them), each with its
observation statistics beside it as a plain ``.npz``. Resumable: a seed with a final model is
skipped, an interrupted one continues from its latest checkpoint. Bounded: ``--time-limit``
per seed stops training and keeps what was reached. Then every final model is evaluated over
``--episodes`` episodes and the best ``--keep`` become the ensemble under
``<out>/<env>/`` in the layout the oracle loads; ``evaluation.json`` records every score.
``--seed N`` trains that one seed and leaves the ensemble alone, so that seeds can train in
separate processes (one per core); ``--evaluate-only`` then picks the ensemble from all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from experts.loading import load_expert
from experts.recipes import ExpertRecipe, load_recipes
from experts.training import RunBusy, RunMismatch, copy_expert, train_seed
from simulation.registry import make_env

EVALUATION_SEED = 10_000
"""Seed k's evaluation episodes start at ``EVALUATION_SEED + k``, far from the training seeds; the
random-action baseline's at ``EVALUATION_SEED``."""


@dataclass(frozen=True)
class Evaluation:
    """Scores of one policy over several episodes (deterministic actions)."""

    returns: list[float]
    mean: float
    std: float
    success_rate: float | None
    """Meta-World: episodes in which the task was solved at some step."""
    crash_rate: float | None = None
    """highway-env: episodes that ended in a collision."""


def evaluate(model_path: Path | None, env_id: str, episodes: int, seed: int) -> Evaluation:
    """An expert's returns over ``episodes`` (deterministic actions); ``model_path=None``: uniformly
    random actions, the baseline experts must clearly beat."""
    expert = None if model_path is None else load_expert(model_path)
    env = make_env(env_id, seed=seed)
    env.action_space.seed(seed)
    returns, successes, crashes = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total, success, crashed = False, 0.0, False, False
        while not done:
            if expert is None:
                action = env.action_space.sample()
            else:
                action = expert.act(np.asarray(obs, dtype=np.float64)[None])[0]
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            success = success or bool(info.get("success", False))
            crashed = crashed or bool(info.get("crashed", False))
            done = terminated or truncated
        returns.append(total)
        successes.append(success)
        crashes.append(crashed)
    env.close()
    is_metaworld, is_highway = "success" in info, "crashed" in info
    return Evaluation(
        returns=returns,
        mean=float(np.mean(returns)),
        std=float(np.std(returns)),
        success_rate=float(np.mean(successes)) if is_metaworld else None,
        crash_rate=float(np.mean(crashes)) if is_highway else None,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="oracle-train-experts",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", required=True)
    parser.add_argument("--seeds", type=int, default=5, help="seeds to train (the paper keeps the best 4 of 5)")
    parser.add_argument("--keep", type=int, default=4, help="best experts kept in the ensemble")
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="train only this seed and leave the ensemble as it is (one process per core); "
        "then pick the ensemble with --evaluate-only --seeds K",
    )
    parser.add_argument("--out", type=Path, default=Path("expert_training"), help="training runs and the ensemble")
    parser.add_argument("--time-limit", type=float, default=20.0, help="minutes of training per seed at most")
    parser.add_argument("--timesteps", type=int, default=None, help="override the recipe's timesteps")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per expert")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--evaluate-only",
        action="store_true",
        help="train nothing: evaluate each seed's last model again (e.g. with more --episodes), re-pick the ensemble",
    )
    args = parser.parse_args(argv)
    if args.seed is not None and (args.evaluate_only or args.seed < 0):
        parser.error("--seed takes a seed >= 0 to train; --evaluate-only evaluates --seeds K seeds 0..K-1")
    recipes = load_recipes()
    if args.env not in recipes:
        print(f"oracle-train-experts: no recipe for {args.env!r}; known: {', '.join(recipes)}", file=sys.stderr)
        return 2
    recipe = recipes[args.env]
    if args.timesteps is not None:
        recipe = ExpertRecipe(**{**asdict(recipe), "timesteps": args.timesteps})
    env_dir = args.out / args.env
    if args.evaluate_only:
        print(f"{args.env}: evaluating {args.seeds} trained seeds again, keeping the best {args.keep}")
        finals = {seed: env_dir / "runs" / f"seed{seed}" / "final.zip" for seed in range(args.seeds)}
        if missing := [str(path) for path in finals.values() if not path.is_file()]:
            print(f"oracle-train-experts: nothing to evaluate, no {', '.join(missing)}", file=sys.stderr)
            return 2
    else:
        seeds = range(args.seeds) if args.seed is None else [args.seed]
        print(
            f"{args.env}: {recipe.algorithm.upper()} x {len(seeds)} seeds, {recipe.timesteps:,} steps each "
            f"(at most {args.time_limit:g} min per seed), "
            + (f"keeping the best {args.keep}" if args.seed is None else f"seed {args.seed} only")
        )
        try:
            finals = {
                seed: train_seed(
                    recipe, seed, env_dir / "runs" / f"seed{seed}", args.time_limit * 60, not args.no_progress
                )
                for seed in seeds
            }
        except (RunMismatch, RunBusy) as error:
            print(f"oracle-train-experts: {error}", file=sys.stderr)
            return 2
        if args.seed is not None:
            _evaluate_seed(finals[args.seed], args.env, args.episodes, args.seed)
            print(
                f"the ensemble in {env_dir} is unchanged; pick it from every trained seed with: "
                f"oracle-train-experts --env {args.env} --evaluate-only --seeds K --keep {args.keep} --out {args.out}"
            )
            return 0
    scores: dict[str, Any] = {}
    for seed, path in finals.items():
        evaluation = _evaluate_seed(path, args.env, args.episodes, seed)
        training = json.loads((path.parent / "training.json").read_text())
        scores[f"seed{seed}"] = {**asdict(evaluation), **training}
    random_policy = evaluate(None, args.env, args.episodes, seed=EVALUATION_SEED)
    print(f"  random actions: {_summary(random_policy)}")
    ranked = sorted(finals, key=lambda s: scores[f"seed{s}"]["mean"], reverse=True)
    kept = ranked[: args.keep]
    # The ensemble lies where the oracle looks: <out>/<env>/*.zip and <out>/<env>/checkpoints/.
    ensemble_dir = env_dir
    for stale in [*ensemble_dir.glob("*.zip"), *ensemble_dir.glob("*.npz"), *ensemble_dir.glob("checkpoints/*")]:
        stale.unlink()
    for seed in kept:
        run_dir = env_dir / "runs" / f"seed{seed}"
        copy_expert(run_dir / "final.zip", ensemble_dir / f"{recipe.algorithm}_seed{seed}.zip")
        for checkpoint in sorted((run_dir / "checkpoints").glob("step_*.zip")):
            copy_expert(checkpoint, ensemble_dir / "checkpoints" / f"seed{seed}_{checkpoint.name}")
    record = {
        "env_id": args.env,
        "algorithm": recipe.algorithm,
        "timesteps": recipe.timesteps,
        "gamma": recipe.gamma,
        "episodes": args.episodes,
        "kept": [f"seed{s}" for s in kept],
        "experts": scores,
        "random": asdict(random_policy),
        "paper_expert_scores": list(recipe.paper_expert_scores),
        "source": recipe.source,
    }
    (env_dir / "evaluation.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"ensemble of {len(kept)} in {ensemble_dir}: oracle-server --env {args.env} --expert-dir {args.out}")
    return 0


def _evaluate_seed(model_path: Path, env_id: str, episodes: int, seed: int) -> Evaluation:
    """Seed ``seed``'s model over its evaluation episodes, with the score printed to the log."""
    evaluation = evaluate(model_path, env_id, episodes, seed=EVALUATION_SEED + seed)
    print(f"  seed {seed}: {_summary(evaluation)} over {episodes} episodes")
    return evaluation


def _summary(evaluation: Evaluation) -> str:
    text = f"{evaluation.mean:.1f} ± {evaluation.std:.1f}"
    if evaluation.success_rate is not None:
        text += f", success {evaluation.success_rate:.0%}"
    if evaluation.crash_rate is not None:
        text += f", crashed {evaluation.crash_rate:.0%}"
    return text


if __name__ == "__main__":
    sys.exit(main())
