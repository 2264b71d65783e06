"""Zenoh sessions that stay where they are told (loopback by default, no multicast scouting)."""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

from protocol.limits import MAX_MESSAGE_BYTES

MSGPACK = zenoh.Encoding("application/msgpack")
"""Encoding of every protocol payload."""

MAX_TRANSPORT_MESSAGE_BYTES = MAX_MESSAGE_BYTES + 64 * 1024
"""Zenoh's own receive limit (its default is 1 GiB): the protocol's limit plus room for the key,
the attachment and Zenoh's headers. A larger message is dropped by the transport before it is
buffered whole, so the protocol's check never sees, and never has to hold, a 100 MB payload."""


def zenoh_config(mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
    """A Zenoh config with multicast and gossip scouting off, and Zenoh's receive limit set from the
    protocol's (``MAX_TRANSPORT_MESSAGE_BYTES``).

    Args:
        mode: ``peer``, ``client`` or ``router``.
        listen: endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``.
        connect: endpoints to connect to.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("transport/link/rx/max_message_size", str(MAX_TRANSPORT_MESSAGE_BYTES))
    return config


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for tests, benchmarks and the demo)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
