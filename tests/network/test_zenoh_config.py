"""Zenoh's own receive limit is the protocol's (issue 14): a 100 MB payload used to be received
and buffered whole before the protocol's 16 MiB check could refuse it."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from network.zenoh_config import (
    MAX_TRANSPORT_MESSAGE_BYTES,
    ZenohConfigError,
    endpoints_or_default,
    free_port,
    zenoh_config,
)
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


# --- a deployment's own Zenoh configuration file (issue 15) ---------------------------------------


def _file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "zenoh.json5"
    path.write_text(text)
    return path


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def test_the_file_sits_between_the_command_and_the_project_defaults(tmp_path: Path) -> None:
    file = _file(tmp_path, """{
      // a client of a router, whose author wants multicast scouting
      mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] }, scouting: { multicast: { enabled: true } },
      transport: { auth: { usrpwd: { user: "learner", password: "pw" } } },
    }""")
    from_file = zenoh_config(file=file)
    assert _get(from_file, "mode") == "client" and _get(from_file, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    assert _get(from_file, "scouting/multicast/enabled") is True  # the file says so
    assert _get(from_file, "scouting/gossip/enabled") is False  # the file is silent: the project's default
    assert _get(from_file, "listen/endpoints") == []  # not Zenoh's "every interface"
    assert _get(from_file, "transport/link/rx/max_message_size") == MAX_TRANSPORT_MESSAGE_BYTES
    assert _get(from_file, "transport/auth/usrpwd/user") == "learner"
    overridden = zenoh_config("peer", ["tcp/127.0.0.1:1"], None, file=file)
    assert _get(overridden, "mode") == "peer" and _get(overridden, "listen/endpoints") == ["tcp/127.0.0.1:1"]
    assert _get(overridden, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    plain = zenoh_config()
    assert _get(plain, "mode") == "peer" and _get(plain, "scouting/multicast/enabled") is False


def test_a_command_default_endpoint_yields_to_the_files_own(tmp_path: Path) -> None:
    with_listen = _file(tmp_path, '{listen: {endpoints: ["tls/127.0.0.1:7448"]}}')
    assert endpoints_or_default(None, with_listen, "listen", ("tcp/127.0.0.1:7447",)) is None
    assert endpoints_or_default(None, with_listen, "connect", ("tcp/127.0.0.1:7447",)) == ("tcp/127.0.0.1:7447",)
    assert endpoints_or_default(["tcp/127.0.0.1:9"], with_listen, "listen", ()) == ("tcp/127.0.0.1:9",)
    assert endpoints_or_default(None, None, "listen", ("tcp/127.0.0.1:7447",)) == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [("{mode: ", "is not JSON5"), ('{mode: "nonsense"}', "zenoh rejects"), ("[1, 2]", "must be an object")],
)
def test_a_bad_file_is_one_clear_error(tmp_path: Path, text: str, fragment: str) -> None:
    with pytest.raises(ZenohConfigError, match=fragment):
        zenoh_config(file=_file(tmp_path, text))
    with pytest.raises(ZenohConfigError, match="cannot read"):
        zenoh_config(file=tmp_path / "missing.json5")


def test_every_command_reads_the_file_and_zenoh_config_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--zenoh-config`` on the oracle, the labelling server, the router, oracle-ask, the demos and the learner;
    ``$ZENOH_CONFIG`` is its default, as for Zenoh's own tools."""
    file = _file(tmp_path, '{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7999"]}}')
    (tmp_path / "bad").mkdir()
    bad = _file(tmp_path / "bad", "{mode: ")
    commands = ("oracle_server.cli", "labelling_server.cli", "network.router", "oracle_server.ask",
                "oracle_server.demo", "learner_client.demo")  # fmt: skip
    for command in commands:
        done = subprocess.run([sys.executable, "-m", command, "--help"], capture_output=True, text=True, timeout=60)
        assert "--zenoh-config FILE" in done.stdout and "$ZENOH_CONFIG" in done.stdout, command
    from oracle_server.cli import configs_from_args

    monkeypatch.setenv("ZENOH_CONFIG", str(file))
    _, service, _ = configs_from_args(["--env", "Hopper-v5"])
    assert service.zenoh_config_file == str(file) and service.listen == ("tcp/127.0.0.1:7447",)
    assert _get(service.zenoh(), "mode") == "client"  # --mode not given: the file's
    assert _get(service.zenoh(), "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    done = subprocess.run([sys.executable, "-m", "oracle_server.cli", "--env", "Hopper-v5", "--zenoh-config", str(bad)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "is not JSON5" in done.stderr
    learner = subprocess.run([sys.executable, "-m", "learner_client.cli", "--env", "Hopper-v5", "--run-dir",
                              str(tmp_path / "run"), "--zenoh-config", str(bad)],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert learner.returncode == 2 and "is not JSON5" in learner.stderr
