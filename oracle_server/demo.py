"""``oracle-demo``: the oracle on Walker2d-v5 answering one query of each type, end to end.

It uses the shipped experts of the environment; without any, it first trains a small PPO expert
with checkpoints into ``demo_experts/`` (a few minutes, with a progress bar), unless one is
already there or in ``--expert-dir``. Then it starts ``oracle-server`` as its own process on a free loopback port,
asks it one query of each of the six types with ``oracle-ask``, and shuts it down.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from oracle_server import ask
from oracle_server.cli import server_command
from oracle_server.experts import ExpertFiles, demo_expert_dir
from oracle_server.training import train_expert
from oracle_server.transport import free_port


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oracle-demo", description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument(
        "--expert-dir",
        type=Path,
        default=None,
        help="default: the shipped experts, else demo_experts/ (trained if empty)",
    )
    parser.add_argument("--state-dir", type=Path, default=Path("oracle_state"))
    parser.add_argument("--train-steps", type=int, default=200_000, help="PPO steps of the demo expert")
    args = parser.parse_args(argv)
    args.expert_dir = demo_expert_dir(args.env, args.expert_dir)

    if not ExpertFiles.find(args.expert_dir, args.env).experts:
        print(
            f"No expert for {args.env} in {args.expert_dir}: training a small PPO expert "
            f"({args.train_steps:,} steps, a few minutes on two cores)."
        )
        started = time.perf_counter()
        path = train_expert(
            args.env, args.expert_dir, timesteps=args.train_steps, seed=0, n_checkpoints=4, progress_bar=True
        )
        print(f"trained {path} in {time.perf_counter() - started:.0f} s")

    port = free_port()
    command = server_command(
        args.env, port=port, answerer_id="oracle-demo", expert_dir=args.expert_dir, state_dir=args.state_dir
    )
    print("starting:", " ".join(command[2:]))
    server = subprocess.Popen(command)
    try:
        code = ask.main(
            ["--env", args.env, "--connect", f"tcp/127.0.0.1:{port}", "--answerer", "oracle-demo", "--wait", "300"]
        )
    finally:
        stopped = stop_server(server)
    return code if stopped else 1


def stop_server(server: subprocess.Popen[bytes]) -> bool:
    """SIGTERM the server and wait for its clean exit; kill it after 30 s."""
    server.send_signal(signal.SIGTERM)
    try:
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        server.kill()
        print("oracle-demo: the server did not stop within 30 s and was killed", file=sys.stderr)
        return False
    return server.returncode == 0


if __name__ == "__main__":
    sys.exit(main())
