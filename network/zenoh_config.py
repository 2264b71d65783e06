"""Zenoh sessions that stay where they are told (loopback by default, no multicast scouting).

A deployment may hand every command Zenoh's own JSON5 configuration (``--zenoh-config FILE``, or
the ``ZENOH_CONFIG`` environment variable): TLS, user/password authentication, access control,
anything Zenoh reads. Three layers, each winning over the next: the command's own ``--mode``,
``--listen`` and ``--connect`` where given; the file; the project's defaults (``PROJECT_DEFAULTS``,
peer mode, no endpoints). So a file that says nothing about scouting still gets no multicast.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import json5
import zenoh

from protocol.limits import MAX_MESSAGE_BYTES

MSGPACK = zenoh.Encoding("application/msgpack")
"""Encoding of every protocol payload."""

MAX_TRANSPORT_MESSAGE_BYTES = MAX_MESSAGE_BYTES + 64 * 1024
"""Zenoh's own receive limit (its default is 1 GiB): the protocol's limit plus room for the key,
the attachment and Zenoh's headers. A larger message is dropped by the transport before it is
buffered whole, so the protocol's check never sees, and never has to hold, a 100 MB payload."""

CONFIG_ENV = "ZENOH_CONFIG"
"""The environment variable Zenoh's own tools read a configuration file from; the default of every
command's ``--zenoh-config``."""

PROJECT_DEFAULTS: dict[str, object] = {
    "mode": "peer",
    # Zenoh's defaults listen on every interface and connect to whatever multicast finds: a
    # process of this project listens and connects only where it is told.
    "listen/endpoints": [],
    "connect/endpoints": [],
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
    "transport/link/rx/max_message_size": MAX_TRANSPORT_MESSAGE_BYTES,
}
"""What a session gets where neither the command nor the configuration file says otherwise."""

MODES = ("peer", "client", "router")


class ZenohConfigError(ValueError):
    """A Zenoh configuration file that cannot be read or that Zenoh rejects."""


def default_config_file() -> str | None:
    """``$ZENOH_CONFIG`` if set and not empty: the default of ``--zenoh-config``."""
    return os.environ.get(CONFIG_ENV) or None


def read_settings(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The settings a JSON5 configuration file states (not Zenoh's defaults for the rest)."""
    try:
        settings = json5.loads(Path(path).read_text())
    except OSError as error:
        raise ZenohConfigError(f"cannot read zenoh config {path}: {error.strerror or error}") from error
    except ValueError as error:
        raise ZenohConfigError(f"zenoh config {path} is not JSON5: {error}") from error
    if not isinstance(settings, dict):
        raise ZenohConfigError(f"zenoh config {path} must be an object, got {type(settings).__name__}")
    return settings


def states(settings: Mapping[str, Any], key: str) -> bool:
    """Whether ``settings`` (a file's, as ``read_settings``) sets the ``/``-separated ``key``."""
    node: Any = settings
    for part in key.split("/"):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def endpoints_or_default(
    given: Sequence[str] | None, file: str | os.PathLike[str] | None, side: str, default: Sequence[str]
) -> tuple[str, ...] | None:
    """A command's ``--listen`` or ``--connect`` (``side``) endpoints: ``given`` where given; else
    None (the file's) where ``file`` states ``<side>/endpoints``; else the command's ``default``."""
    if given is not None:
        return tuple(given)
    if file is not None and states(read_settings(file), f"{side}/endpoints"):
        return None
    return tuple(default)


def zenoh_config(
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    file: str | os.PathLike[str] | None = None,
) -> zenoh.Config:
    """A Zenoh config: the command's settings over ``file``'s over ``PROJECT_DEFAULTS``.

    Args:
        mode: ``peer``, ``client`` or ``router`` (None: the file's, else peer).
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447`` (None: the file's, else none).
        connect: endpoints to connect to (None: the file's, else none).
        file: a Zenoh JSON5 configuration file (TLS, authentication, access control, ...).

    Raises:
        ZenohConfigError: the file cannot be read, or Zenoh rejects it or a setting.
        ValueError: an unknown mode.
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    settings = read_settings(file) if file is not None else {}
    try:
        config = zenoh.Config.from_file(str(file)) if file is not None else zenoh.Config()
    except zenoh.ZError as error:
        raise ZenohConfigError(f"zenoh rejects the config {file}: {error}") from error
    given: dict[str, object] = {"mode": mode, "listen/endpoints": listen, "connect/endpoints": connect}
    for key, default in PROJECT_DEFAULTS.items():
        value = given.get(key)
        if value is None and states(settings, key):
            continue
        value = default if value is None else value
        try:
            config.insert_json5(key, json.dumps(list(value) if isinstance(value, tuple) else value))
        except zenoh.ZError as error:
            raise ZenohConfigError(f"zenoh rejects {key} = {value!r}: {error}") from error
    return config


def endpoints_of(config: zenoh.Config) -> str:
    """Where a session of ``config`` listens, else where it connects, in words (a "ready" line)."""
    found = json.loads(config.get_json("listen/endpoints")) or json.loads(config.get_json("connect/endpoints"))
    return ", ".join(found) if isinstance(found, list) else json.dumps(found)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for tests, benchmarks and the demo)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
