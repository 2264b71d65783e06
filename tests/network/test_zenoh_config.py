"""Zenoh's own receive limit is the protocol's (issue 14): a 100 MB payload used to be received
and buffered whole before the protocol's 16 MiB check could refuse it."""

from __future__ import annotations

import time

import zenoh

from network.zenoh_config import MAX_TRANSPORT_MESSAGE_BYTES, free_port, zenoh_config
from protocol.limits import MAX_MESSAGE_BYTES


def test_the_transport_drops_what_the_protocol_would_refuse_and_keeps_serving() -> None:
    assert MAX_MESSAGE_BYTES < MAX_TRANSPORT_MESSAGE_BYTES < 2 * MAX_MESSAGE_BYTES
    port = free_port()
    received: list[int] = []

    def answer(query: zenoh.Query) -> None:
        received.append(len(query.payload.to_bytes()) if query.payload is not None else 0)
        query.reply(query.key_expr, b"ok")

    with zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])) as server:
        server.declare_queryable("limit/test", answer)
        with zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as client:
            time.sleep(0.5)
            oversized = list(client.get("limit/test", payload=bytes(MAX_TRANSPORT_MESSAGE_BYTES + 1024), timeout=3))
            assert received == [] and not any(r.ok for r in oversized)
            time.sleep(1.0)  # the link is re-established
            within = list(client.get("limit/test", payload=bytes(MAX_MESSAGE_BYTES), timeout=10))
            assert received == [MAX_MESSAGE_BYTES] and within and within[0].ok is not None
