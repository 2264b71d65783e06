"""``rlhf-router``: a Zenoh router from the Python package, for machines without ``zenohd``.

The official router ``zenohd`` is the anchor of a deployment (``docs/deployment.md``); it reads the
same JSON5 configuration (``zenohd -c FILE``). Where it cannot be installed, this command opens a
Zenoh session in router mode with the project's defaults (loopback, no multicast scouting), the
file's settings (TLS, user/password, access control) and ``--listen``/``--connect`` on top, and
routes until SIGTERM or Ctrl-C. Answerers and askers join it as clients: ``--mode client --connect
tcp/<router>:7447`` (peers behind a router do not hear each other with gossip scouting off).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

import zenoh

from network.server_cli import STOP_POLL_S, ServerStop, add_zenoh_arguments, configure_logging, run_server
from network.zenoh_config import endpoints_of, endpoints_or_default, zenoh_config

log = logging.getLogger("rlhf_router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where the router listens unless told otherwise (loopback only)."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rlhf-router", description=__doc__.splitlines()[0])
    add_zenoh_arguments(parser, listen=DEFAULT_LISTEN, with_mode=False)
    parser.add_argument("--log-level", default="INFO", help="logging level: DEBUG, INFO, WARNING (default: INFO)")
    return parser


def router_config(args: argparse.Namespace) -> zenoh.Config:
    """The router's Zenoh configuration from its options (``ValueError``: a bad file or endpoint)."""
    listen = endpoints_or_default(args.listen, args.zenoh_config, "listen", (DEFAULT_LISTEN,))
    return zenoh_config("router", listen, args.connect, args.zenoh_config)


def serve(config: zenoh.Config, stop: ServerStop) -> None:
    with zenoh.open(config) as session:
        log.info("router %s routing on %s", session.info.zid(), endpoints_of(config))
        stop.serving()
        while not stop.wait(STOP_POLL_S):
            pass
    log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    return run_server("rlhf-router", lambda stop: serve(router_config(args), stop))


if __name__ == "__main__":
    sys.exit(main())
