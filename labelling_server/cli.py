"""``labelling-server --env Hopper-v5``: people answer the learner's queries in a web page.

It starts the oracle's machinery for the environment (simulators, experts, calibration, clusters;
never its simulated teacher), the render workers and the web app, then joins the Zenoh network as
an answerer of the same keys as ``oracle-server``.

``labelling-server labellers add|remove|list`` is the organiser's side: it writes the file of
people who may log in (``--labellers``), printing each new person's invite link.
"""

from __future__ import annotations

import argparse
import getpass
import ipaddress
import logging
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import uvicorn
import zenoh

import labelling_server  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from common import settings
from ground_truth.world import World
from labelling_server.access import (
    Access,
    Labeller,
    LabellerFile,
    Mode,
    hash_password,
    new_invite,
    read_labellers,
    session_secret,
    write_labellers,
)
from labelling_server.board import TaskBoard
from labelling_server.config import WORLD_DEFAULTS, LabellingConfig
from labelling_server.human import HumanAnswerer
from labelling_server.label_log import LabelLog
from labelling_server.render import RenderPool
from labelling_server.web import create_app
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
from protocol import ErrorCode
from protocol.errors import AnswerError

log = logging.getLogger("labelling_server")

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
"""Beside the oracle's default 7447, so both run on one machine with their defaults."""


DEFAULT_LABELLERS = Path("labellers.toml")
HEARTBEATS_PER_TIMEOUT = 4
"""The page's heartbeat comes this many times per heartbeat timeout: a few may be late or lost."""
EPILOG = """\
Who may log in: `labelling-server labellers add NAME` writes labellers.toml and prints NAME's invite
link; start with --labellers labellers.toml (see `labelling-server labellers --help`). Without
--labellers or --token the page is open to anyone who reaches it, so it stays on loopback."""


def build_parser() -> argparse.ArgumentParser:
    """``LabellingConfig``'s options (each field's default, type and docstring), then the network's."""
    description = "People answer feedback queries of the protocol in a web page."
    parser = argparse.ArgumentParser(prog="labelling-server", description=description, epilog=EPILOG)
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
    if not _is_loopback(config.host) and config.labellers is None:
        # A shared token would let anyone holding it answer under another's name.
        raise ValueError(
            f"--host {config.host} exposes the page beyond this machine: give --labellers FILE, a login per "
            "person (`labelling-server labellers add NAME` writes it)"
        )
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


def access_of(config: LabellingConfig) -> Access:
    """Who may log in (``ValueError`` for a labellers file that does not parse), said in the log."""
    access = Access(LabellerFile(config.labellers) if config.labellers else None, config.token)
    if access.mode is Mode.LABELLERS:
        count = len(access.labellers.people()) if access.labellers else 0
        log.info("%d labellers may log in (%s); changes to the file count at once", count, config.labellers)
        if count == 0:
            log.warning("nobody can log in yet: add people with `labelling-server labellers add NAME`")
    elif access.mode is Mode.TOKEN:
        log.warning("one access token for all: names are not checked (anyone with the token can answer as "
                    "anyone); give --labellers FILE for a login per person")  # fmt: skip
    else:
        log.warning("open mode: anyone who reaches the page logs in under any name (fine for a study on this "
                    "machine; give --labellers FILE for a login per person)")  # fmt: skip
    return access


def serve(config: LabellingConfig, service_config: ServiceConfig, stop: ServerStop, access: Access) -> None:
    answerer_id = service_config.answerer_id
    started = time.perf_counter()
    # Every worker process is spawned before the Zenoh session opens: a process forked after it opens can hang.
    world = World.create(config.world)
    renders = RenderPool(config.world.env_id, config.render_size, n_workers=config.render_workers)
    label_log = LabelLog(config.world.env_state_dir / "labels.sqlite")
    board = TaskBoard(config.lease_timeout_s, label_log, config.heartbeat_timeout_s, config.undo_window_s)
    secret = session_secret(config.session_secret_path)
    answerer: HumanAnswerer | None = None
    try:
        answerer = HumanAnswerer(world, answerer_id, renders, board, config.feedback_types, config.render_size,
                                 f"http://{config.host}:{config.port}/")  # fmt: skip
        app = create_app(answerer, board, access, secret, session_cookie=f"labelling_session_{config.port}",
                         heartbeat_s=config.heartbeat_timeout_s / HEARTBEATS_PER_TIMEOUT)  # fmt: skip
        web = uvicorn.Server(uvicorn.Config(app, host=config.host, port=config.port, log_level="warning"))
        # In a thread, uvicorn installs no signal handlers: the main thread keeps SIGTERM and stops in order.
        web_thread = threading.Thread(target=web.run, name="web", daemon=True)
        web_thread.start()
        while not web.started:
            if not web_thread.is_alive():
                raise OSError(f"the web server could not start on {config.host}:{config.port}")
            time.sleep(0.05)
        with zenoh.open(service_config.zenoh()) as session:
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
                stop.serving()
                while not stop.wait(STOP_POLL_S):
                    pass
            finally:
                log.info("shutting down: queries still waiting for people get 'overloaded'")
                board.cancel_all(AnswerError(ErrorCode.OVERLOADED, "the labelling server is shutting down"))
                service.stop()
                web.should_exit = True
                web_thread.join(timeout=10)
    finally:
        if answerer is not None:
            answerer.close()
        renders.close()
        world.close()
        label_log.close()
        log.info("stopped")


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["labellers"]:
        return labellers_main(argv[1:])
    try:
        config, service_config, log_level = configs_from_args(argv)
        configure_logging(log_level)
        access = access_of(config)
    except ValueError as error:  # a field's own check (an unknown environment), an exposed page, a bad file
        print(f"labelling-server: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS
    return run_server("labelling-server", lambda stop: serve(config, service_config, stop, access))


# --- the organiser's side: who may log in ---------------------------------------------------------


def build_labellers_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labelling-server labellers",
        description="The people who may log in to a labelling server (its --labellers file). A running "
        "server reads every change at once; replacing or removing a person ends their sessions.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    add = commands.add_parser("add", help="add a person (or replace their credentials) and print their invite link")
    add.add_argument("name", help="1-64 letters, digits, _ . or -: recorded with every answer they give")
    add.add_argument("--password", action="store_true",
                     help="set a password (asked twice; read from standard input when it is not a terminal) "
                          "instead of an invite link")  # fmt: skip
    add.add_argument("--invite", action="store_true", help="an invite link as well as --password")
    add.add_argument("--url", default="http://127.0.0.1:8300/",
                     help="the page's address as people reach it (default: %(default)s)")  # fmt: skip
    remove = commands.add_parser("remove", help="remove a person: their invite link, password and sessions end")
    remove.add_argument("name")
    commands.add_parser("list", help="who may log in, and how")
    for command in commands.choices.values():
        command.add_argument("--file", type=Path, default=DEFAULT_LABELLERS,
                             help="the labellers file (default: %(default)s)")  # fmt: skip
    return parser


def labellers_main(argv: Sequence[str]) -> int:
    args = build_labellers_parser().parse_args(argv)
    try:
        people = read_labellers(args.file) if args.file.exists() else {}
        if args.command == "list":
            for person in people.values():
                ways = [w for w, set_ in (("password", person.password), ("invite link", person.invite)) if set_]
                print(f"{person.name}: {' and '.join(ways)}")
            return 0
        if args.command == "remove":
            if people.pop(args.name, None) is None:
                raise ValueError(f"{args.name} is not in {args.file}")
            write_labellers(args.file, people)
            print(f"removed {args.name} from {args.file}")
            return 0
        return _add_labeller(args, people)
    except ValueError as error:
        print(f"labelling-server labellers: {error}", file=sys.stderr)
        return EXIT_BAD_ARGUMENTS


def _add_labeller(args: argparse.Namespace, people: dict[str, Labeller]) -> int:
    password = hash_password(_read_password()) if args.password else None
    token, invite = new_invite() if args.invite or not args.password else (None, None)
    replaced = args.name in people
    people[args.name] = Labeller(args.name, password, invite)
    write_labellers(args.file, people)
    print(f"{'replaced' if replaced else 'added'} {args.name} in {args.file}")
    if replaced:
        print(f"  {args.name}'s earlier invite link, password and sessions no longer work")
    if token is not None:
        print(f"  invite link (for {args.name} only: it logs in as them): {args.url.rstrip('/')}/#invite={token}")
    if password is not None:
        print(f"  {args.name} logs in with their name and the password")
    print(f"  the server takes --labellers {args.file}; a running one sees the change at once")
    return 0


def _read_password() -> str:
    if not sys.stdin.isatty():
        return sys.stdin.readline().rstrip("\n")
    password = getpass.getpass("password: ")
    if getpass.getpass("again: ") != password:
        raise ValueError("the two passwords differ")
    return password


if __name__ == "__main__":
    sys.exit(main())
