"""The command-line skeleton both servers share: answerer and network options, exit codes, and a
main loop that stops in order on SIGTERM or Ctrl-C."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import uuid
from collections.abc import Callable

import zenoh

from network.answerer import ServiceConfig
from network.zenoh_config import CONFIG_ENV, MODES, default_config_file, endpoints_or_default
from protocol import DEFAULT_NAMESPACE

EXIT_OK = 0
EXIT_BAD_ARGUMENTS = 2
EXIT_STARTUP_FAILED = 3
STOP_POLL_S = 0.2
"""How often a server's main thread looks for a stop request (it also runs the signal handlers):
a SIGTERM delivered to one of Zenoh's threads only runs its Python handler once the main thread
wakes, so a long wait would delay the stop by as much."""

log = logging.getLogger(__name__)


class StartupInterrupted(BaseException):
    """SIGTERM or SIGINT came while the server was starting: the startup unwinds, closing what it started.

    A ``BaseException``, as ``KeyboardInterrupt`` is, so that no ``except Exception`` on the way swallows it."""


class ServerStop(threading.Event):
    """Set by SIGTERM or SIGINT once the server is ``serving()``. Before, a signal raises ``StartupInterrupted``
    in the main thread instead: a startup (experts, calibration, clusters: minutes on a fresh machine) never
    looks at the event, and used to go on and serve, stopping only then."""

    def __init__(self) -> None:
        super().__init__()
        self._serving = False
        self._interrupted = False

    def serving(self) -> None:
        """The server now stops in order at ``stop.wait``: from here a signal sets the event."""
        self._serving = True

    def on_signal(self, signum: int, frame: object) -> None:
        if not self._serving:
            if self._interrupted:
                return  # a second Ctrl-C must not break the first one's unwinding
            self._interrupted = True
            raise StartupInterrupted(signal.Signals(signum).name)
        # Never take a lock inside a signal handler: the interrupted main thread may hold the
        # event's own lock (inside stop.wait), and set() would then deadlock. A thread sets it.
        threading.Thread(target=self.set, daemon=True).start()


def add_server_arguments(parser: argparse.ArgumentParser, *, expert_dir_dest: str) -> None:
    """``--no-experts`` (the same setting as ``--expert-dir none``, stored at ``expert_dir_dest``) and
    ``--log-level``, as both servers take them."""
    parser.add_argument("--no-experts", dest=expert_dir_dest, action="store_const", const=None,
                        default=argparse.SUPPRESS, help="load no experts (as --expert-dir none)")  # fmt: skip
    parser.add_argument("--log-level", default="INFO", help="logging level: DEBUG, INFO, WARNING (default: INFO)")


def add_network_arguments(parser: argparse.ArgumentParser, *, answerer: str, listen: str, pending_help: str) -> None:
    """The Zenoh options of an answerer (``answerer``: the prefix of its random id)."""
    network = parser.add_argument_group("network")
    network.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="key prefix of this deployment")
    network.add_argument("--answerer-id", default=None, help=f"this process's id (default: {answerer}-<random>)")
    add_zenoh_arguments(network, listen=listen)
    network.add_argument("--max-pending", type=int, default=ServiceConfig.max_pending, help=pending_help)


def add_zenoh_arguments(
    parser: argparse._ActionsContainer,
    *,
    listen: str | None = None,
    connect: str | None = None,
    with_mode: bool = True,
) -> None:
    """``--zenoh-config``, ``--mode`` (unless not ``with_mode``), ``--listen`` and ``--connect``, as
    every command that opens a Zenoh session takes them (``listen``, ``connect``: the command's
    default endpoint, for the help)."""
    parser.add_argument(
        "--zenoh-config", metavar="FILE", default=default_config_file(),
        help="Zenoh's own JSON5 configuration (TLS, user/password, access control); the options here "
        f"apply on top, and no multicast scouting unless it says so (default: ${CONFIG_ENV})",
    )  # fmt: skip
    if with_mode:
        parser.add_argument(
            "--mode", default=None, choices=MODES, help="zenoh mode (default: the config file's, else peer)"
        )
    sides = (("--listen", listen, "listen on"), ("--connect", connect, "connect to, e.g. a router's"))
    for flag, default, what in sides:
        parser.add_argument(
            flag, action="append", default=None, metavar="ENDPOINT",
            help=f"endpoint to {what}, repeatable (default: the config file's, else {default or 'none'})",
        )  # fmt: skip


def service_config_from_args(
    args: argparse.Namespace, *, answerer: str, listen: str, n_threads: int | None = None
) -> ServiceConfig:
    """The ``ServiceConfig`` of ``add_network_arguments``'s options (``answerer``: the random id's prefix)."""
    return ServiceConfig(
        answerer_id=args.answerer_id or f"{answerer}-{uuid.uuid4().hex[:8]}",
        namespace=args.namespace,
        mode=args.mode,
        listen=endpoints_or_default(args.listen, args.zenoh_config, "listen", (listen,)),
        connect=tuple(args.connect) if args.connect is not None else None,
        zenoh_config_file=args.zenoh_config,
        max_pending=args.max_pending,
        n_threads=ServiceConfig.n_threads if n_threads is None else n_threads,
    )


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def run_server(prog: str, serve: Callable[[ServerStop], None]) -> int:
    """Run ``serve(stop)`` until SIGTERM or SIGINT sets ``stop``; the exit code of how it went.

    ``serve`` calls ``stop.serving()`` once it serves; a signal before that stops its startup (exit 0). It
    raises ``ValueError`` for a bad setting (printed, exit 2) and ``OSError`` or a Zenoh error when it cannot
    start (logged, exit 3).
    """
    stop = ServerStop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, stop.on_signal)
    try:
        serve(stop)
    except StartupInterrupted as signalled:
        log.info("%s stopped by %s while starting", prog, signalled)
        return EXIT_OK
    except ValueError as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    except (OSError, zenoh.ZError) as error:
        log.error("%s could not start: %s", prog, error)
        return EXIT_STARTUP_FAILED
    return EXIT_OK
