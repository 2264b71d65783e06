"""How much reward-model training beside the agent slows PPO's env-steps/s, by where it runs.

Hopper-v5 PPO (the expert recipe, 4 envs) for 20k steps, each mode in a fresh process, one after
the other in one run (the machine is shared: compare within a run):

- ``true``: plain PPO on the recording envs;
- ``scoring``: the same, with ``LearnedRewardVecEnv`` scoring every step with six reward models;
- ``thread``: scoring, and a torch training loop of a reward model in a thread of the agent's process;
- ``process``: scoring, and the same training loop in another process at nice 10.

This is why the learner's feedback side is a process of its own.

Run:  python bench/agent_interference.py
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

STEPS = 20_000
MODES = ("true", "scoring", "thread", "process")


def burn(stop: threading.Event) -> None:
    import torch

    from learner_client.reward.model import MaskedMLP

    torch.set_num_threads(1)
    model = MaskedMLP(14)
    optimizer = torch.optim.AdamW(model.parameters())
    x = torch.randn(4, 32 * 50, 14)
    while not stop.is_set():
        loss = model(x).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


def run_mode(mode: str) -> float:
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize

    from learner_client.agent.envs import LearnedRewardVecEnv
    from learner_client.agent.run import algorithm_kwargs, make_vec_env
    from learner_client.config import LearnerConfig
    from learner_client.reward.joint import JointReward, RewardSnapshot
    from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
    from protocol import FeedbackType

    torch.set_num_threads(1)
    config = LearnerConfig(env_id="Hopper-v5")
    venv: VecEnv = make_vec_env(config, lambda _: None)
    if mode != "true":
        encoder = FeatureEncoder((11,), 3, None)
        models = [MaskedMLP(encoder.dim, RewardNetConfig(seed=i)) for i in range(6)]
        joint = JointReward()
        joint.publish(RewardSnapshot(1, TypedRewardNet(models).eval(), encoder, tuple(FeedbackType)),
                      np.zeros((0, 11)), np.zeros((0, 3)))  # fmt: skip
        venv = LearnedRewardVecEnv(venv, joint)
    kwargs = algorithm_kwargs(config)
    model = PPO("MlpPolicy", VecNormalize(venv, gamma=kwargs.get("gamma", 0.99)), seed=0, device="cpu", **kwargs)
    stop = threading.Event()
    other: subprocess.Popen[bytes] | None = None
    if mode == "thread":
        threading.Thread(target=burn, args=(stop,), daemon=True).start()
    elif mode == "process":
        other = subprocess.Popen([sys.executable, __file__, "--burn"])
    started = time.perf_counter()
    model.learn(STEPS)
    elapsed = time.perf_counter() - started
    stop.set()
    if other is not None:
        other.terminate()
        other.wait()
    time.sleep(0.5)  # let the burning thread leave torch before the interpreter exits
    return model.num_timesteps / elapsed


def main() -> int:
    if sys.argv[1:] == ["--burn"]:
        import os

        os.nice(10)
        burn(threading.Event())
        return 0
    if len(sys.argv) > 2 and sys.argv[1] == "--mode":
        print(f"{run_mode(sys.argv[2]):.1f}")
        return 0
    speeds = {}
    for mode in MODES:
        out = subprocess.run([sys.executable, __file__, "--mode", mode], capture_output=True, text=True, check=True)
        speeds[mode] = float(out.stdout.strip().splitlines()[-1])
        print(
            f"{mode:8s} {speeds[mode]:7.0f} env-steps/s  ({speeds[mode] / speeds['true']:.2f}x plain PPO)", flush=True
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
