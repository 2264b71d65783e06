"""What each type's reward model of a run thinks of behaviour of three qualities, and how the joint
reward weighs them: the diagnosis behind the validation gates (``learner_client/reward/validation.py``).

Rolls out random actions, the run's own final policy (stochastic, as it trains) and the first
shipped expert, scores every step with the run's saved reward models (``reward_models.npz``), and
prints per type: the mean standardised reward of each behaviour, its correlation with the true
reward over all steps and over the agent's, and the mean share of the joint reward's weight it
gets (inverse variance and mean, with and without the run's gates). Continuous-action environments.

Run:  python -m bench.learning.probe --run-dir runs/learning/HalfCheetah-v5/mix/seed0
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

Policy = Callable[[np.ndarray], np.ndarray]


def rollout(env_id: str, policy: Policy, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``steps`` steps of ``policy`` (reset on episode ends): observations, actions, true rewards."""
    from simulation.simulators import make_simulator

    sim = make_simulator(env_id)
    observations, actions, rewards = [], [], []
    obs = sim.reset(seed=seed)
    try:
        for t in range(steps):
            action = np.asarray(policy(obs), np.float64)
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated = sim.step(action)
            rewards.append(reward)
            if terminated or truncated:
                obs = sim.reset(seed=seed + t + 1)
    finally:
        sim.close()
    return np.array(observations), np.array(actions), np.array(rewards)


def behaviours(run_dir: Path, env_id: str, steps: int) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    from experts.loading import SHIPPED_EXPERT_DIR, load_expert
    from learner_client.agent.evaluation import observation_normaliser
    from learner_client.agent.run import ALGORITHMS

    config = json.loads((run_dir / "config.json").read_text())
    agent = ALGORITHMS[config["algorithm"]].load(run_dir / "agent.zip", device="cpu")
    normalise = observation_normaliser(run_dir / "normalization.npz")
    expert = load_expert(sorted((SHIPPED_EXPERT_DIR / env_id).glob("*.policy.npz"))[0])
    rng = np.random.default_rng(0)
    return {
        "random": rollout(env_id, lambda o: rng.uniform(agent.action_space.low, agent.action_space.high), steps, 0),
        "agent": rollout(env_id, lambda o: agent.predict(normalise(o.astype(np.float32)))[0], steps, 1),
        "expert": rollout(env_id, lambda o: expert.act(o[None])[0], steps, 2),
    }


def probe(run_dir: Path, steps: int = 2000) -> str:
    from learner_client.messages import EncoderSpec, load_model_message, publish_message
    from learner_client.reward.joint import Combination, JointReward, combine

    config = json.loads((run_dir / "config.json").read_text())
    env_id = config["env_id"]
    message = load_model_message(run_dir / "reward_models.npz")
    data = behaviours(run_dir, env_id, steps)
    observations = np.concatenate([d[0] for d in data.values()])
    actions = np.concatenate([d[1] for d in data.values()])
    true = np.concatenate([d[2] for d in data.values()])
    labels = np.concatenate([[name] * len(d[0]) for name, d in data.items()])
    spec = EncoderSpec(observations.shape[1:], actions.shape[1], None)
    joint = JointReward(Combination.INVERSE_VARIANCE, shift=0.0)
    publish_message(joint, message, spec)
    z, variance, _ = joint.scored(observations, actions, update=False)
    trained = message.trained
    gates = np.asarray(message.gates) if message.gates is not None else None
    agent = labels == "agent"
    lines = [f"{run_dir}: reward models v{message.version}, {steps} steps of each behaviour", ""]
    lines.append(
        "| type | " + " | ".join(f"z {k}" for k in data) + " | r all | r agent | gate | IV weight | IV weight, gated |"
    )
    lines.append("|---|" + "---|" * (len(data) + 5))
    inverse = 1.0 / np.maximum(variance, 1e-3)
    shares = inverse / inverse.sum(axis=0)
    gated = inverse * (gates[:, None] if gates is not None else 1.0)
    gated_shares = gated / gated.sum(axis=0)
    for row, feedback_type in enumerate(trained):
        means = " | ".join(f"{z[row][labels == k].mean():.2f}" for k in data)
        gate = f"{gates[row]:.2f}" if gates is not None else "-"
        lines.append(
            f"| {feedback_type.value} | {means} | {_r(z[row], true):.2f} | {_r(z[row][agent], true[agent]):.2f} "
            f"| {gate} | {shares[row].mean():.2f} | {gated_shares[row].mean():.2f} |"
        )
    lines.append("")
    lines.append("| joint | " + " | ".join(f"{k}" for k in data) + " | r all | r agent |")
    lines.append("|---|" + "---|" * (len(data) + 2))
    for name, combination, g in (
        ("inverse variance", Combination.INVERSE_VARIANCE, None),
        ("mean", Combination.MEAN, None),
        ("inverse variance, gated", Combination.INVERSE_VARIANCE, gates),
        ("mean, gated", Combination.MEAN, gates),
    ):
        if g is None and "gated" in name:
            continue
        j = combine(z, variance, combination, g)
        means = " | ".join(f"{j[labels == k].mean():.2f}" for k in data)
        lines.append(f"| {name} | {means} | {_r(j, true):.2f} | {_r(j[agent], true[agent]):.2f} |")
    lines.append(f"| true reward | {' | '.join(f'{true[labels == k].mean():.2f}' for k in data)} | 1 | 1 |")
    return "\n".join(lines)


def _r(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 1e-12 and b.std() > 1e-12 else 0.0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.probe", description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", type=Path, required=True)
    p.add_argument("--steps", type=int, default=2000, help="steps of each behaviour")
    args = p.parse_args(argv)
    for name in ("config.json", "agent.zip", "reward_models.npz"):
        if not (args.run_dir / name).is_file():
            print(f"probe: {args.run_dir / name} does not exist", file=sys.stderr)
            return 2
    print(probe(args.run_dir, args.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
