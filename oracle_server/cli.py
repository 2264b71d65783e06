"""``oracle-server --env Walker2d-v5``: the long-running oracle process."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import zenoh

from oracle_server.config import OracleConfig, ServiceConfig
from oracle_server.experts import SHIPPED_EXPERT_DIR
from oracle_server.oracle import Oracle
from oracle_server.service import AnswererService
from oracle_server.teacher import TeacherConfig
from oracle_server.transport import zenoh_config
from protocol import DEFAULT_NAMESPACE, FeedbackType

log = logging.getLogger("oracle_server")

EXIT_OK = 0
EXIT_BAD_ARGUMENTS = 2
EXIT_STARTUP_FAILED = 3

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where an oracle listens unless told otherwise (loopback only)."""
STOP_POLL_S = 0.2
"""How often the main thread looks for a stop request (it also runs the signal handlers)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="oracle-server",
        description="Simulated human feedback of six types, served over Zenoh.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", required=True, help="environment id, e.g. Walker2d-v5")
    add_answerer_arguments(
        parser,
        types_help="comma-separated feedback types it answers (others: unsupported_type, e.g. left to people)",
        experts_help="directory with <env>/*.zip or *.policy.npz experts (default: the ones shipped in the package)",
    )
    parser.add_argument(
        "--state-dir",
        type=Path,
        default=Path("oracle_state"),
        help="where calibration, rating bins and clusters persist",
    )
    teacher = parser.add_argument_group("simulated teacher")
    teacher.add_argument("--beta", type=float, default=0.0, help="noise of the paper's model (one for all types)")
    teacher.add_argument("--teacher-seed", type=int, default=0, help="with the query id, fixes every random draw")
    teacher.add_argument(
        "--equal-fraction",
        type=float,
        default=0.1,
        help="pairs closer than this fraction of the return std are 'equal'",
    )
    teacher.add_argument(
        "--rationality", type=float, default=None, help="B-Pref Boltzmann rationality (default: perfectly rational)"
    )
    teacher.add_argument("--myopia", type=float, default=1.0, help="B-Pref myopic discount (1: none)")
    teacher.add_argument("--mistake-prob", type=float, default=0.0, help="B-Pref probability of a random answer")
    teacher.add_argument(
        "--skip-quantile", type=float, default=0.0, help="B-Pref: skip items valued below this quantile"
    )
    calibration = parser.add_argument_group("calibration and clusters")
    calibration.add_argument("--calibration-steps", type=int, default=2000, help="steps from each calibration policy")
    calibration.add_argument("--calibration-segments", type=int, default=100, help="segments from each policy")
    calibration.add_argument(
        "--rating-window", type=int, default=10_000, help="returns the rating bins follow (0: fixed)"
    )
    calibration.add_argument("--clusters", type=int, default=1000, help="k of the (state, action) k-means")
    calibration.add_argument("--refit-every", type=int, default=20_000, help="new pairs between full re-fits")
    add_network_arguments(
        parser, answerer="oracle", listen=DEFAULT_LISTEN, pending_help="queued queries before 'overloaded'"
    )
    parser.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="simulator worker processes (0: inline)"
    )
    parser.add_argument("--log-level", default="INFO")
    return parser


def add_answerer_arguments(parser: argparse.ArgumentParser, *, types_help: str, experts_help: str) -> None:
    """``--types``, ``--expert-dir`` and ``--no-experts``, as every answerer takes them."""
    parser.add_argument("--types", default=",".join(t.value for t in FeedbackType), help=types_help)
    parser.add_argument("--expert-dir", type=Path, default=SHIPPED_EXPERT_DIR, help=experts_help)
    parser.add_argument("--no-experts", action="store_true", help="load no experts")


def add_network_arguments(parser: argparse.ArgumentParser, *, answerer: str, listen: str, pending_help: str) -> None:
    """The Zenoh options of an answerer (``answerer``: the prefix of its random id)."""
    network = parser.add_argument_group("network")
    network.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="key prefix of this deployment")
    network.add_argument("--answerer-id", default=None, help=f"this process's id (default: {answerer}-<random>)")
    network.add_argument("--mode", default="peer", choices=["peer", "client", "router"], help="zenoh mode")
    network.add_argument(
        "--listen", action="append", default=None, help=f"endpoint to listen on (repeatable; default {listen})"
    )
    network.add_argument(
        "--connect", action="append", default=[], help="endpoint to connect to (repeatable), e.g. a router's"
    )
    network.add_argument("--max-pending", type=int, default=64, help=pending_help)


def server_command(
    env_id: str,
    *,
    port: int,
    answerer_id: str,
    expert_dir: Path | None,
    state_dir: Path,
    extra: Sequence[str] = (),
    interpreter_options: Sequence[str] = (),
) -> list[str]:
    """The command line of an ``oracle-server`` in a new Python process, listening on 127.0.0.1:``port``
    (for the demo, the benchmarks, the tests and anything else that starts one).

    Args:
        extra: further ``oracle-server`` options.
        interpreter_options: options of the Python interpreter itself, e.g. ``["-X", "faulthandler"]``.
    """
    command = [
        sys.executable,
        *interpreter_options,
        "-m",
        "oracle_server.cli",
        "--env",
        env_id,
        "--state-dir",
        str(state_dir),
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--answerer-id",
        answerer_id,
    ]
    command += ["--no-experts"] if expert_dir is None else ["--expert-dir", str(expert_dir)]
    return [*command, *extra]


def parse_types(text: str) -> tuple[FeedbackType, ...]:
    """``rating,comparison`` as feedback types (ValueError naming the known ones)."""
    try:
        types = tuple(FeedbackType(t.strip()) for t in text.split(",") if t.strip())
    except ValueError as error:
        raise ValueError(f"--types: {error}; known: {', '.join(t.value for t in FeedbackType)}") from None
    if not types:
        raise ValueError("--types: name at least one feedback type")
    return types


def configs_from_args(args: argparse.Namespace) -> tuple[OracleConfig, ServiceConfig]:
    teacher = TeacherConfig(
        beta=args.beta,
        seed=args.teacher_seed,
        equal_fraction=args.equal_fraction,
        rationality=args.rationality,
        myopia=args.myopia,
        mistake_prob=args.mistake_prob,
        skip_quantile=args.skip_quantile,
    )
    oracle = OracleConfig(
        env_id=args.env,
        feedback_types=parse_types(args.types),
        expert_dir=None if args.no_experts else args.expert_dir,
        state_dir=args.state_dir,
        teacher=teacher,
        n_workers=args.workers,
        calibration_steps=args.calibration_steps,
        calibration_segments=args.calibration_segments,
        rating_window=args.rating_window,
        n_clusters=args.clusters,
        refit_every=args.refit_every,
    )
    listen = tuple(args.listen) if args.listen is not None else (DEFAULT_LISTEN,)
    service = ServiceConfig(
        answerer_id=args.answerer_id or f"oracle-{uuid.uuid4().hex[:8]}",
        namespace=args.namespace,
        mode=args.mode,
        listen=listen,
        connect=tuple(args.connect),
        max_pending=args.max_pending,
    )
    return oracle, service


def serve(oracle_config: OracleConfig, service_config: ServiceConfig, stop: threading.Event) -> None:
    """Run the oracle until ``stop`` is set, then shut down in order."""
    started = time.perf_counter()
    # Workers are spawned before the Zenoh session opens (see zenoh.md: fork after open hangs).
    oracle = Oracle.create(oracle_config, service_config.answerer_id)
    try:
        with zenoh.open(zenoh_config(service_config.mode, service_config.listen, service_config.connect)) as session:
            service = AnswererService(oracle, service_config)
            service.start(session)
            log.info(
                "ready in %.1f s: %s answers %s as %s on %s",
                time.perf_counter() - started,
                oracle_config.env_id,
                ", ".join(t.value for t in oracle.feedback_types),
                service_config.answerer_id,
                ", ".join(service_config.listen or service_config.connect),
            )
            try:
                # Short waits: a SIGTERM delivered to one of Zenoh's threads only runs its Python
                # handler once the main thread wakes, so a long wait would delay the stop by as much.
                next_save = time.monotonic() + service_config.status_period_s
                while not stop.wait(STOP_POLL_S):
                    if time.monotonic() >= next_save:
                        oracle.save(wait=False)  # never delay a stop behind a cluster re-fit
                        next_save += service_config.status_period_s
            finally:
                log.info("shutting down: no new queries, finishing those in flight")
                service.stop()
    finally:
        oracle.close()
        log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        oracle_config, service_config = configs_from_args(args)
    except ValueError as error:
        print(f"oracle-server: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        # Never take a lock inside a signal handler: the interrupted main thread may hold the
        # event's own lock (inside stop.wait), and set() would then deadlock. A thread sets it.
        signal.signal(sig, lambda *_: threading.Thread(target=stop.set, daemon=True).start())
    try:
        serve(oracle_config, service_config, stop)
    except (ValueError, OSError, zenoh.ZError) as error:
        log.error("could not start: %s", error)
        return EXIT_STARTUP_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
