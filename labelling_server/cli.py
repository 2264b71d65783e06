"""``labelling-server --env Hopper-v5``: people answer the learner's queries in a web page.

It starts the oracle's machinery for the environment (simulators, experts, calibration, clusters;
never its simulated teacher), the render workers and the web app, then joins the Zenoh network as
an answerer of the same keys as ``oracle-server``.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path

import uvicorn
import zenoh

import labelling_server  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from labelling_server.board import LabelLog, TaskBoard
from labelling_server.human import HumanAnswerer
from labelling_server.render import RenderPool
from labelling_server.web import create_app
from oracle_server.cli import add_answerer_arguments, add_network_arguments, parse_types
from oracle_server.config import OracleConfig, ServiceConfig
from oracle_server.oracle import Oracle, OracleError
from oracle_server.service import AnswererService
from oracle_server.transport import zenoh_config
from protocol import ErrorCode

log = logging.getLogger("labelling_server")

EXIT_OK, EXIT_BAD_ARGUMENTS, EXIT_STARTUP_FAILED = 0, 2, 3
DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
"""Beside the oracle's default 7447, so both run on one machine with their defaults."""
STOP_POLL_S = 0.2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labelling-server",
        description="People answer feedback queries of the protocol in a web page.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--env", required=True, help="environment id, e.g. Hopper-v5")
    add_answerer_arguments(
        parser,
        types_help="comma-separated feedback types people answer here (others: unsupported_type)",
        experts_help="<env>/ experts (continuous control: the behaviours people choose demonstrations and "
        "corrections from; default: the shipped ones)",
    )
    parser.add_argument(
        "--state-dir", type=Path, default=Path("labelling_state"), help="calibration, clusters, answer log"
    )
    web = parser.add_argument_group("web")
    web.add_argument("--host", default="127.0.0.1", help="address of the web page (loopback by default)")
    web.add_argument("--port", type=int, default=8300)
    web.add_argument("--token", default=None, help="access token people log in with (required off loopback)")
    web.add_argument("--lease-timeout", type=float, default=300.0, help="seconds before an unanswered query returns")
    web.add_argument("--render-size", type=int, default=240, help="frame size in pixels")
    web.add_argument("--render-workers", type=int, default=1, help="processes rendering clips")
    calibration = parser.add_argument_group("calibration and clusters")
    calibration.add_argument("--clusters", type=int, default=50, help="k of the k-means (few: people judge each)")
    calibration.add_argument("--calibration-steps", type=int, default=2000)
    calibration.add_argument("--calibration-segments", type=int, default=100)
    add_network_arguments(
        parser,
        answerer="labelling",
        listen=DEFAULT_LISTEN,
        pending_help="queries waiting for people before 'overloaded'",
    )
    parser.add_argument("--workers", type=int, default=1, help="simulator worker processes (replay checks, rollouts)")
    parser.add_argument("--log-level", default="INFO")
    return parser


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(args: argparse.Namespace, stop: threading.Event) -> None:
    types = parse_types(args.types)
    if not _is_loopback(args.host) and not args.token:
        raise ValueError(f"--host {args.host} exposes the page beyond this machine: give --token too")
    answerer_id = args.answerer_id or f"labelling-{uuid.uuid4().hex[:8]}"
    config = OracleConfig(
        env_id=args.env,
        expert_dir=None if args.no_experts else args.expert_dir,
        state_dir=args.state_dir,
        n_workers=args.workers,
        calibration_steps=args.calibration_steps,
        calibration_segments=args.calibration_segments,
        n_clusters=args.clusters,
    )
    service_config = ServiceConfig(
        answerer_id=answerer_id,
        namespace=args.namespace,
        mode=args.mode,
        listen=tuple(args.listen) if args.listen is not None else (DEFAULT_LISTEN,),
        connect=tuple(args.connect),
        max_pending=args.max_pending,
        n_threads=args.max_pending,  # each waiting query holds a thread until people answer it
    )
    started = time.perf_counter()
    # Every worker process is spawned before the Zenoh session opens (zenoh.md: no fork after open).
    ground = Oracle.create(config, answerer_id)
    renders = RenderPool(args.env, args.render_size, n_workers=args.render_workers)
    label_log = LabelLog(config.env_state_dir / "labels.sqlite")
    board = TaskBoard(args.lease_timeout, label_log)
    try:
        answerer = HumanAnswerer(ground, renders, board, types, args.render_size, f"http://{args.host}:{args.port}/")
        web = uvicorn.Server(
            uvicorn.Config(create_app(answerer, board, args.token), host=args.host, port=args.port, log_level="warning")
        )
        # In a thread, uvicorn installs no signal handlers: the main thread keeps SIGTERM and stops in order.
        web_thread = threading.Thread(target=web.run, name="web", daemon=True)
        web_thread.start()
        while not web.started:
            if not web_thread.is_alive():
                raise OSError(f"the web server could not start on {args.host}:{args.port}")
            time.sleep(0.05)
        with zenoh.open(zenoh_config(service_config.mode, service_config.listen, service_config.connect)) as session:
            service = AnswererService(answerer, service_config)
            service.start(session)
            log.info(
                "ready in %.1f s: people answer %s for %s at http://%s:%d/ as %s",
                time.perf_counter() - started,
                ", ".join(t.value for t in answerer.feedback_types),
                args.env,
                args.host,
                args.port,
                answerer_id,
            )
            try:
                while not stop.wait(STOP_POLL_S):
                    pass
            finally:
                log.info("shutting down: queries still waiting for people get 'overloaded'")
                board.cancel_all(OracleError(ErrorCode.OVERLOADED, "the labelling server is shutting down"))
                service.stop()
                web.should_exit = True
                web_thread.join(timeout=10)
    finally:
        renders.close()
        ground.close()
        label_log.close()
        log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        # As in oracle-server: never take a lock in a signal handler; a thread sets the event.
        signal.signal(sig, lambda *_: threading.Thread(target=stop.set, daemon=True).start())
    try:
        serve(args, stop)
    except ValueError as error:
        print(f"labelling-server: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    except (OSError, zenoh.ZError) as error:
        log.error("could not start: %s", error)
        return EXIT_STARTUP_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
