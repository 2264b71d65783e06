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


Scored = tuple[np.ndarray, np.ndarray]
"""Per step: the reward paid, and whether it was scored below the clip."""


def replay(
    run_dir: Path, episodes: int, deterministic: bool, learned: Callable[[np.ndarray, np.ndarray], Scored] | None = None
) -> list[dict[str, float]]:
    """Per episode: true return, steps, share of steps flipped, mean and largest |torso angle|, mean forward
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
            row = {"return": played.true_return, "steps": float(played.length),
                   "flipped": float(np.mean(angles > FLIPPED_RAD)),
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


class LearnedReward:
    """A run's last published reward models, combined, gated, shifted and clipped as its config says.

    Attributes:
        threshold: the combined score (in std) below which the clip pays 0: ``-shift``, or
            ``-REWARD_SHIFT`` for a run without the shift (where the default clip would have).
        clipped: whether the run was paid 0 there.
    """

    def __init__(self, run_dir: Path) -> None:
        from learner_client.messages import load_model_message
        from learner_client.reward.joint import REWARD_SHIFT, JointReward

        config = json.loads((run_dir / "config.json").read_text())
        self.message = load_model_message(run_dir / "reward_models.npz")
        clip = config.get("reward_clip", True)  # runs from before the option were clipped
        self.joint = JointReward(config["combination"], config["reward_shift"], config["gate_by_validation"],
                                 config["gate_power"], clip, config.get("learn_shift", False))  # fmt: skip
        shift = self.joint.shift_for(self.message.level)
        self.threshold = -(shift or REWARD_SHIFT)
        self.clipped = bool(shift) and clip

    def publish(self, observation_shape: tuple[int, ...], action_width: int) -> None:
        """Score with the run's models from now on (once; the encoder needs the action's width)."""
        from learner_client.messages import EncoderSpec, publish_message

        if self.joint.snapshot is None:
            publish_message(self.joint, self.message, EncoderSpec(observation_shape, action_width, None))

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> Scored:
        from learner_client.reward.joint import combine

        self.publish(observations.shape[1:], actions.reshape(len(actions), -1).shape[1])
        z, variance, weights = self.joint.scored(observations, actions, update=False)
        combined = combine(z, variance, self.joint.combination, weights)
        return self.joint.shifted(combined), combined < self.threshold


def learned_reward(run_dir: Path) -> LearnedReward:
    """The run's learned reward as training paid it.

    Raises:
        FileNotFoundError: the run directory holds no ``reward_models.npz`` (a true-reward run).
    """
    path = run_dir / "reward_models.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: a true-reward run has no learned reward to score")
    return LearnedReward(run_dir)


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
    for i, row in enumerate(replay(args.run_dir, args.episodes, not args.stochastic, learned)):
        line = (f"episode {i}: return {row['return']:7.0f} in {row['steps']:.0f} steps, flipped {row['flipped']:.2f}, "
                f"|torso angle| mean {row['angle_mean']:.2f} max {row['angle_max']:.2f}, forward speed "
                f"{row['speed_first_half']:+.1f} then {row['speed_second_half']:+.1f}")  # fmt: skip
        if learned is not None:
            line += (f", learned reward {row['learned_first_half']:+.2f} then {row['learned_second_half']:+.2f}"
                     f" ({row['below_clip']:.1%} of steps below {learned.threshold:g} std"
                     f"{', paid 0' if learned.clipped else ': not clipped here'})")  # fmt: skip
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
