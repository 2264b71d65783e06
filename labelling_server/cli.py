"""``labelling-server --env Hopper-v5``: people answer the learner's queries in a web page.

It starts the oracle's machinery for the environment (simulators, experts, calibration, clusters;
never its simulated teacher), the render workers and the web app, then joins the Zenoh network as
an answerer of the same keys as ``oracle-server``.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
import threading
import time
from collections.abc import Sequence

import uvicorn
import zenoh

import labelling_server  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from common import settings
from ground_truth.world import World
from labelling_server.board import LabelLog, TaskBoard
from labelling_server.config import WORLD_DEFAULTS, LabellingConfig
from labelling_server.human import HumanAnswerer
from labelling_server.render import RenderPool
from labelling_server.web import create_app
from network.answerer import AnswererService, ServiceConfig
from network.server_cli import (
    EXIT_BAD_ARGUMENTS,
    STOP_POLL_S,
    add_network_arguments,
    add_server_arguments,
    configure_logging,
    run_server,
    service_config_from_args,
)
from network.zenoh_config import zenoh_config
from protocol import ErrorCode
from protocol.errors import AnswerError

log = logging.getLogger("labelling_server")

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
"""Beside the oracle's default 7447, so both run on one machine with their defaults."""


def build_parser() -> argparse.ArgumentParser:
    """``LabellingConfig``'s options (each field's default, type and docstring), then the network's."""
    description = "People answer feedback queries of the protocol in a web page."
    parser = argparse.ArgumentParser(prog="labelling-server", description=description)
    settings.add_config_option(parser)
    settings.add_options(parser, LabellingConfig, defaults=WORLD_DEFAULTS)
    add_server_arguments(parser, expert_dir_dest="world.expert_dir")
    add_network_arguments(parser, answerer="labelling", listen=DEFAULT_LISTEN,
                          pending_help="queries waiting for people before 'overloaded'")  # fmt: skip
    return parser


def configs_from_args(argv: Sequence[str] | None) -> tuple[LabellingConfig, ServiceConfig, str]:
    """The server's and its service's configuration (defaults, ``--config FILE``, the options), and
    the logging level."""
    args, values = settings.parse_args(build_parser(), LabellingConfig, argv, defaults=WORLD_DEFAULTS)
    config: LabellingConfig = settings.build(LabellingConfig, values)
    if not _is_loopback(config.host) and not config.token:
        raise ValueError(f"--host {config.host} exposes the page beyond this machine: give --token too")
    # Each query waiting for people holds a thread until they answer it.
    service = service_config_from_args(args, answerer="labelling", listen=DEFAULT_LISTEN, n_threads=args.max_pending)
    return config, service, args.log_level


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(config: LabellingConfig, service_config: ServiceConfig, stop: threading.Event) -> None:
    answerer_id = service_config.answerer_id
    started = time.perf_counter()
    # Every worker process is spawned before the Zenoh session opens: a process forked after it opens can hang.
    world = World.create(config.world)
    renders = RenderPool(config.world.env_id, config.render_size, n_workers=config.render_workers)
    label_log = LabelLog(config.world.env_state_dir / "labels.sqlite")
    board = TaskBoard(config.lease_timeout_s, label_log)
    try:
        answerer = HumanAnswerer(world, answerer_id, renders, board, config.feedback_types, config.render_size,
                                 f"http://{config.host}:{config.port}/")  # fmt: skip
        web = uvicorn.Server(
            uvicorn.Config(
                create_app(answerer, board, config.token), host=config.host, port=config.port, log_level="warning"
            )
        )
        # In a thread, uvicorn installs no signal handlers: the main thread keeps SIGTERM and stops in order.
        web_thread = threading.Thread(target=web.run, name="web", daemon=True)
        web_thread.start()
        while not web.started:
            if not web_thread.is_alive():
                raise OSError(f"the web server could not start on {config.host}:{config.port}")
            time.sleep(0.05)
        with zenoh.open(zenoh_config(service_config.mode, service_config.listen, service_config.connect)) as session:
            service = AnswererService(answerer, service_config)
            service.start(session)
            log.info(
                "ready in %.1f s: people answer %s for %s at http://%s:%d/ as %s",
                time.perf_counter() - started,
                ", ".join(t.value for t in answerer.feedback_types),
                config.world.env_id,
                config.host,
                config.port,
                answerer_id,
            )
            try:
                while not stop.wait(STOP_POLL_S):
                    pass
            finally:
                log.info("shutting down: queries still waiting for people get 'overloaded'")
                board.cancel_all(AnswerError(ErrorCode.OVERLOADED, "the labelling server is shutting down"))
                service.stop()
                web.should_exit = True
                web_thread.join(timeout=10)
    finally:
        renders.close()
        world.close()
        label_log.close()
        log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    try:
        config, service_config, log_level = configs_from_args(argv)
    except ValueError as error:  # a field's own check (an unknown environment), or an exposed page
        print(f"labelling-server: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    configure_logging(log_level)
    return run_server("labelling-server", lambda stop: serve(config, service_config, stop))


if __name__ == "__main__":
    sys.exit(main())
