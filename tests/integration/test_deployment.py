"""Beyond one machine (issue 15): the project's processes behind a router with TLS, user/password
authentication and access control, configured from the example files under ``docker/zenoh/`` (so
the documented files are the tested ones). Certificates are made here with ``openssl``."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

import protocol as p
from network import processes
from network.asker import FeedbackClient
from network.zenoh_config import free_port, zenoh_config
from tests.support import TEST_ENV
from tests.support.answerers import ENV, Impostor, ScriptedAnswerer, rating_query
from tests.support.servers import running_server

EXAMPLES = Path(__file__).resolve().parents[2] / "docker" / "zenoh"


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def _certificate(directory: Path, name: str, ca: str = "ca") -> None:
    """``name.key`` and ``name.pem`` with CN ``name``, for 127.0.0.1, signed by ``ca``."""
    key, csr, ext = (directory / f"{name}.{suffix}" for suffix in ("key", "csr", "ext"))
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(key),
             "-out", str(csr), "-subj", f"/CN={name}")  # fmt: skip
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    ca_pem, ca_key, pem = directory / f"{ca}.pem", directory / f"{ca}.key", directory / f"{name}.pem"
    _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key), "-CAcreateserial",
             "-out", str(pem), "-days", "2", "-extfile", str(ext))  # fmt: skip


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A study CA with certificates for the router, an oracle, a learner; a stranger from another CA."""
    directory = tmp_path_factory.mktemp("certs")
    for ca in ("ca", "other-ca"):
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", str(directory / f"{ca}.key"), "-out", str(directory / f"{ca}.pem"), "-days", "2",
                 "-subj", f"/CN={ca}")  # fmt: skip
    for name in ("router", "oracle", "learner"):
        _certificate(directory, name)
    _certificate(directory, "stranger", ca="other-ca")
    return directory


def example(name: str, certs: Path, directory: Path, *, client: str | None = None, **replace: str) -> Path:
    """The example file ``docker/zenoh/<name>`` with its /certs paths in ``certs`` (``client``: whose
    certificate is client.pem), and each ``replace`` key's text replaced by its value."""
    text = (EXAMPLES / name).read_text().replace("/certs/", f"{certs}/")
    if client is not None:
        text = text.replace(f"{certs}/client.", f"{certs}/{client}.")
    for old, new in replace.items():
        text = text.replace(old, new)
    path = directory / f"{client or 'router'}-{name}"
    path.write_text(text)
    return path


@contextlib.contextmanager
def router(config: Path, endpoint: str, log_path: Path) -> Iterator[None]:
    """``rlhf-router`` with ``config``, listening on ``endpoint``; it must stop cleanly."""
    command = [sys.executable, "-m", "network.router", "--zenoh-config", str(config), "--listen", endpoint]
    process = processes.spawn(command, log_path=log_path)
    port = int(endpoint.rsplit(":", 1)[1])
    try:
        deadline = time.monotonic() + 30
        while not processes.listening(port):
            assert process.poll() is None and time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.05)
        yield
    finally:
        assert processes.stop(process, 20) == 0, log_path.read_text()


def wait_for(client: FeedbackClient, answerer: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while answerer not in client.answerers(timeout=1.0):
        assert time.monotonic() < deadline, f"{answerer} never appeared"


def test_mutual_tls_and_access_control_keep_out_strangers_and_rogue_answerers(
    certs: Path, tiny_expert_dir: Path, tmp_path: Path, segments: list[p.Segment]
) -> None:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    with router(example("router-mtls-acl.json5", certs, tmp_path), endpoint, tmp_path / "router.log"):
        oracle_file = example("client-mtls.json5", certs, tmp_path, client="oracle")
        # The oracle joins the router over TLS as a peer; it also listens on loopback tcp, where the
        # test harness checks that it is ready.
        args = ("--workers", "1", "--zenoh-config", str(oracle_file), "--mode", "peer", "--connect", endpoint)
        with running_server(tmp_path / "oracle", "oracle-tls", expert_dir=tiny_expert_dir, args=args):
            learner_file = example("client-mtls.json5", certs, tmp_path, client="learner")
            with (
                zenoh.open(zenoh_config(connect=[endpoint], file=learner_file)) as learner,
                zenoh.open(zenoh_config(connect=[endpoint], file=learner_file)) as rogue,
            ):
                client = FeedbackClient(learner, TEST_ENV)
                wait_for(client, "oracle-tls")
                reply = client.ask(p.RatingQuery("tls-1", TEST_ENV, segments=(segments[0],)), "oracle-tls")
                assert isinstance(reply, p.RatingReply) and reply.answerer == "oracle-tls"

                heard: list[bytes] = []
                subscriber = learner.declare_subscriber(p.Keys().all_feedback(), lambda s: heard.append(b"x"))
                impostor = Impostor(rogue, "rogue", TEST_ENV)  # an asker's certificate: may not answer
                rogue.put(p.Keys().feedback(p.FeedbackType.RATING), b"forged record")
                time.sleep(1.0)
                assert sorted(client.answerers()) == ["oracle-tls"] and impostor.entities
                key = p.Keys().query(TEST_ENV, p.FeedbackType.RATING, "rogue")
                assert not [r for r in learner.get(key, payload=p.encode(rating_query("r")), timeout=2) if r.ok]
                assert heard == []
                subscriber.undeclare()

            for stranger in (
                example("client-mtls.json5", certs, tmp_path, client="stranger"),  # signed by another CA
                example("client-tls.json5", certs, tmp_path),  # no certificate at all
            ):
                with pytest.raises(zenoh.ZError, match="Unable to connect"):
                    zenoh.open(zenoh_config(connect=[endpoint], file=stranger))


def test_user_password_and_access_control(certs: Path, tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text((EXAMPLES / "users.example.txt").read_text())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_file = example("router-usrpwd-acl.json5", certs, tmp_path, **{"/etc/rlhf/users.txt": str(users)})
    learner_file = example("client-usrpwd.json5", certs, tmp_path)
    oracle_file = example("client-usrpwd.json5", certs, tmp_path, client="oracle",
                          **{'"learner"': '"oracle"', "change-me-too": "change-me-oracle"})  # fmt: skip
    wrong_file = example("client-usrpwd.json5", certs, tmp_path, client="wrong", **{"change-me-too": "guessed"})
    with router(router_file, endpoint, tmp_path / "router.log"):
        with (
            zenoh.open(zenoh_config(connect=[endpoint], file=oracle_file)) as oracle,
            zenoh.open(zenoh_config(connect=[endpoint], file=learner_file)) as learner,
            zenoh.open(zenoh_config(connect=[endpoint], file=learner_file)) as rogue,
        ):
            scripted = ScriptedAnswerer(oracle, lambda q, _: p.RatingReply(q.query_id, "scripted", ratings=(2, 2)))
            impostor = Impostor(rogue, "rogue")
            time.sleep(1.0)
            client = FeedbackClient(learner, ENV)
            assert sorted(client.answerers()) == ["scripted"] and impostor.entities
            assert client.ask(rating_query("u1"), "scripted").ratings == (2, 2)  # type: ignore[union-attr]
            assert scripted.calls == 1
        for refused in (wrong_file, example("client-tls.json5", certs, tmp_path, **{"tls/": "tcp/"})):
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(zenoh_config(connect=[endpoint], file=refused))
    assert json.loads(zenoh_config(file=router_file).get_json("access_control/enabled")) is True

