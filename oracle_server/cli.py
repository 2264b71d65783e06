"""``oracle-server --env Walker2d-v5``: the long-running oracle process."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence

import zenoh

from common import settings
from common.files import save_text
from network.answerer import AnswererService, ServiceConfig
from network.server_cli import (
    EXIT_BAD_ARGUMENTS,
    STOP_POLL_S,
    ServerStop,
    add_network_arguments,
    add_server_arguments,
    configure_logging,
    run_server,
    service_config_from_args,
)
from network.zenoh_config import endpoints_of
from oracle_server.config import OracleConfig

log = logging.getLogger("oracle_server")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where an oracle listens unless told otherwise (loopback only)."""


def build_parser() -> argparse.ArgumentParser:
    """``OracleConfig``'s options (each field's default, type and docstring), then the network's."""
    parser = argparse.ArgumentParser(
        prog="oracle-server", description="Simulated human feedback of six types, served over Zenoh."
    )
    settings.add_config_option(parser)
    settings.add_options(parser, OracleConfig)
    add_server_arguments(parser, expert_dir_dest="world.expert_dir")
    add_network_arguments(
        parser, answerer="oracle", listen=DEFAULT_LISTEN, pending_help="queued queries before 'overloaded'"
    )
    return parser


def configs_from_args(argv: Sequence[str] | None) -> tuple[OracleConfig, ServiceConfig, str]:
    """The oracle's and its service's configuration (defaults, then ``--config FILE``, then the
    options), and the logging level."""
    args, values = settings.parse_args(build_parser(), OracleConfig, argv)
    oracle: OracleConfig = settings.build(OracleConfig, values)
    return oracle, service_config_from_args(args, answerer="oracle", listen=DEFAULT_LISTEN), args.log_level


def serve(oracle_config: OracleConfig, service_config: ServiceConfig, stop: ServerStop) -> None:
    """Run the oracle until ``stop`` is set, then shut down in order."""
    started = time.perf_counter()
    # Workers are spawned before the Zenoh session opens: a process forked after it opens can hang.
    from oracle_server.oracle import Oracle  # imports torch and SB3: not needed for --help or bad options

    log.info("starting %s for %s: simulation workers and experts, calibration, clusters (each says how far it is)",
             service_config.answerer_id, oracle_config.env_id)  # fmt: skip
    oracle = Oracle.create(oracle_config, service_config.answerer_id)
    effective = oracle_config.world.env_state_dir / "oracle_config.toml"
    save_text(effective, settings.to_toml(oracle_config))  # oracle-server --config reads it back
    try:
        zenoh_config = service_config.zenoh()  # read once: the session and the ready line
        with zenoh.open(zenoh_config) as session:
            service = AnswererService(oracle, service_config)
            service.start(session)
            log.info(
                "ready in %.1f s: %s answers %s as %s on %s",
                time.perf_counter() - started,
                oracle_config.env_id,
                ", ".join(t.value for t in oracle.feedback_types),
                service_config.answerer_id,
                endpoints_of(zenoh_config),
            )
            try:
                stop.serving()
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
    try:
        oracle_config, service_config, log_level = configs_from_args(argv)
    except ValueError as error:  # a field's own check (e.g. the teacher's beta)
        print(f"oracle-server: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    configure_logging(log_level)
    return run_server("oracle-server", lambda stop: serve(oracle_config, service_config, stop))


if __name__ == "__main__":
    sys.exit(main())
