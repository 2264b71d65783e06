"""``oracle-demo``: the oracle on Walker2d-v5 answering one query of each type, end to end.

It uses the shipped experts of the environment; without any, it first trains a small PPO expert
with checkpoints into ``demo_experts/`` (a few minutes, with a progress bar), unless one is
already there or in ``--expert-dir``. Then it starts ``oracle-server`` as its own process on a free loopback port,
asks it one query of each of the six types with ``oracle-ask``, and shuts it down.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from experts.training import add_demo_expert_arguments, demo_experts
from network.processes import oracle_command, spawn, stop_and_report
from network.zenoh_config import default_config_file, free_port
from oracle_server import ask


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oracle-demo", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    parser.add_argument("--env", default="Walker2d-v5", help="environment id")
    add_demo_expert_arguments(parser)
    parser.add_argument("--state-dir", type=Path, default=Path("oracle_state"), help="the oracle's own state")
    parser.add_argument("--zenoh-config", default=default_config_file(), metavar="FILE",
                        help="Zenoh's own JSON5 configuration for the oracle and oracle-ask (default: $ZENOH_CONFIG); "
                        "the demo's own loopback endpoints apply on top")  # fmt: skip
    args = parser.parse_args(argv)
    args.expert_dir = demo_experts(args.env, args.expert_dir, train_steps=args.train_steps)

    port = free_port()
    command = oracle_command(
        args.env, port=port, answerer_id="oracle-demo", expert_dir=args.expert_dir, state_dir=args.state_dir,
        extra=["--zenoh-config", args.zenoh_config] if args.zenoh_config else [],
    )  # fmt: skip
    print("starting:", " ".join(command[2:]))
    server = spawn(command)
    try:
        file = ["--zenoh-config", args.zenoh_config] if args.zenoh_config else []
        code = ask.main(["--env", args.env, "--connect", f"tcp/127.0.0.1:{port}", "--answerer", "oracle-demo",
                         "--wait", "300", *file])  # fmt: skip
    finally:
        stopped = stop_and_report(server, "the oracle")
    return code if stopped else 1


if __name__ == "__main__":
    sys.exit(main())
