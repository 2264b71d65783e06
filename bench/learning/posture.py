"""How a finished run's policy moves, episode by episode: return, torso angle and forward speed.

A final policy can run at expert pace in some episodes and go nowhere in others; its mean return
hides which. This replays ``learner-client evaluate``'s episodes (same seeds) and reads the torso's
pitch and the forward speed from the observation, so a flip (|angle| > 1.6 rad) and a stuck pose
(a tilted torso at speed 0) tell apart (``diagnosis.md`` H9f).

Run:  python -m bench.learning.posture --run-dir runs/check/HalfCheetah-v5/mix/seed0 --stochastic
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

FLIPPED_RAD = 1.6
POSTURE_INDEX = {"HalfCheetah": (1, 8), "Walker2d": (1, 8), "Hopper": (1, 5)}
"""Per environment family: the observation's (torso pitch, forward speed) indices (positions exclude x)."""


def replay(run_dir: Path, episodes: int, deterministic: bool) -> list[dict[str, float]]:
    """Per episode: true return, share of steps flipped, mean and largest |torso angle|, mean forward
    speed over each half.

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
            rows.append({"return": played.true_return, "flipped": float(np.mean(angles > FLIPPED_RAD)),
                         "angle_mean": float(angles.mean()), "angle_max": float(angles.max()),
                         "speed_first_half": float(speeds[:half].mean()),
                         "speed_second_half": float(speeds[half:].mean())})  # fmt: skip
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.posture", description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--stochastic", action="store_true", help="sample actions (default: the policy's mean)")
    args = p.parse_args(argv)
    if not (args.run_dir / "agent.zip").is_file():
        print(f"posture: {args.run_dir} holds no agent.zip: is it a learner run?", file=sys.stderr)
        return 2
    for i, row in enumerate(replay(args.run_dir, args.episodes, deterministic=not args.stochastic)):
        print(f"episode {i}: return {row['return']:7.0f}, flipped {row['flipped']:.2f}, |torso angle| mean "
              f"{row['angle_mean']:.2f} max {row['angle_max']:.2f}, forward speed {row['speed_first_half']:+.1f} "
              f"then {row['speed_second_half']:+.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
