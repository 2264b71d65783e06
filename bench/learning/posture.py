"""How a finished run's policy moves, episode by episode: return, torso angle and forward speed.

A final policy can run at expert pace in some episodes and go nowhere in others; its mean return
hides which. This replays ``learner-client evaluate``'s episodes (same seeds) and reads the torso's
pitch and the forward speed from the observation, so a flip (|angle| > 1.6 rad) and a stuck pose
(a tilted torso at speed 0) tell apart (``diagnosis.md`` H9f). With ``--reward`` it also scores
every step as the agent was paid in training, by the run's last reward models
(``reward_models.npz``) under its own combination, gates and shift: the mean learned reward of each
half, and the share of steps scored below ``-shift`` std (``-REWARD_SHIFT`` for a run without the
shift), where the clip pays every step the same 0 (or would have, for a run without it).

Run:  python -m bench.learning.posture --run-dir runs/check/HalfCheetah-v5/mix/seed0 --stochastic --reward
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

FLIPPED_RAD = 1.6
POSTURE_INDEX = {"HalfCheetah": (1, 8), "Walker2d": (1, 8), "Hopper": (1, 5)}
"""Per environment family: the observation's (torso pitch, forward speed) indices (positions exclude x)."""


LearnedReward = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``(observations, actions)`` -> the reward paid at each step and whether it was scored below the clip."""


def replay(
    run_dir: Path, episodes: int, deterministic: bool, learned: LearnedReward | None = None
) -> list[dict[str, float]]:
    """Per episode: true return, share of steps flipped, mean and largest |torso angle|, mean forward
    speed over each half; with ``learned``, the mean learned reward of each half and the share of
    steps below the clip.

    Raises:
        FileNotFoundError: ``run_dir`` holds no ``config.json`` (or, known environment, no ``agent.zip``).
        ValueError: no posture indices for the run's environment (before any model is loaded).
    """
    from learner_client.agent.evaluation import SavedPolicy

    env_id = json.loads((run_dir / "config.json").read_text())["env_id"]
    family = env_id.split("-")[0]
    if family not in POSTURE_INDEX:
        raise ValueError(f"no posture indices for {env_id}; known: {', '.join(POSTURE_INDEX)}")
    angle_at, speed_at = POSTURE_INDEX[family]
    rows = []
    with SavedPolicy(run_dir) as policy:
        for episode in range(episodes):
            played = policy.play(episode, deterministic)
            angles, speeds = np.abs(played.observations[:, angle_at]), played.observations[:, speed_at]
            half = len(speeds) // 2
            row = {"return": played.true_return, "flipped": float(np.mean(angles > FLIPPED_RAD)),
                   "angle_mean": float(angles.mean()), "angle_max": float(angles.max()),
                   "speed_first_half": float(speeds[:half].mean()),
                   "speed_second_half": float(speeds[half:].mean())}  # fmt: skip
            if learned is not None:
                paid, below = learned(played.observations, played.actions)
                row["learned_first_half"] = float(paid[:half].mean())
                row["learned_second_half"] = float(paid[half:].mean())
                row["below_clip"] = float(below.mean())
            rows.append(row)
    return rows


def learned_reward(run_dir: Path) -> LearnedReward:
    """The run's last published reward models, combined, gated and shifted as its config says.

    Raises:
        FileNotFoundError: the run directory holds no ``reward_models.npz`` (a true-reward run).
    """
    from learner_client.messages import EncoderSpec, load_model_message, snapshot_from
    from learner_client.reward.joint import REWARD_SHIFT, JointReward, combine

    path = run_dir / "reward_models.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: a true-reward run has no learned reward to score")
    config = json.loads((run_dir / "config.json").read_text())
    message = load_model_message(path)
    clip = config.get("reward_clip", True)  # runs from before the option were clipped
    joint = JointReward(config["combination"], config["reward_shift"], config["gate_by_validation"],
                        config["gate_power"], clip)  # fmt: skip

    def score(observations: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if joint.snapshot is None:  # built here: the encoder needs the action's width
            spec = EncoderSpec(observations.shape[1:], actions.reshape(len(actions), -1).shape[1], None)
            joint.publish_with_stats(snapshot_from(message, spec), message.stats_mean, message.stats_var,
                                     message.stats_count)  # fmt: skip
        z, variance, weights = joint.scored(observations, actions, update=False)
        combined = combine(z, variance, joint.combination, weights)
        return joint.shifted(combined), combined + (joint.shift or REWARD_SHIFT) < 0

    return score


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.posture", description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--stochastic", action="store_true", help="sample actions (default: the policy's mean)")
    p.add_argument("--reward", action="store_true", help="score every step with the run's learned reward")
    args = p.parse_args(argv)
    if not (args.run_dir / "agent.zip").is_file():
        print(f"posture: {args.run_dir} holds no agent.zip: is it a learner run?", file=sys.stderr)
        return 2
    if args.reward and not (args.run_dir / "reward_models.npz").is_file():
        print(f"posture: {args.run_dir} holds no reward_models.npz: --reward needs a learned-reward run",
              file=sys.stderr)  # fmt: skip
        return 2
    learned = learned_reward(args.run_dir) if args.reward else None
    if learned is not None:
        from learner_client.config import REWARD_SHIFT

        config = json.loads((args.run_dir / "config.json").read_text())
        threshold = config["reward_shift"] or REWARD_SHIFT
        clipped = ", paid 0" if config["reward_shift"] and config.get("reward_clip", True) else ": not clipped here"
    for i, row in enumerate(replay(args.run_dir, args.episodes, not args.stochastic, learned)):
        line = (f"episode {i}: return {row['return']:7.0f}, flipped {row['flipped']:.2f}, |torso angle| mean "
                f"{row['angle_mean']:.2f} max {row['angle_max']:.2f}, forward speed {row['speed_first_half']:+.1f} "
                f"then {row['speed_second_half']:+.1f}")  # fmt: skip
        if learned is not None:
            line += (f", learned reward {row['learned_first_half']:+.2f} then {row['learned_second_half']:+.2f}"
                     f" ({row['below_clip']:.1%} of steps below -{threshold:g} std{clipped})")  # fmt: skip
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
