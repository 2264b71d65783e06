"""``labelling-server --labellers FILE`` as a process: a person added with the organiser's command
logs in with the printed invite link (a name alone is refused), stays logged in across a restart
(the session key is kept in the state directory), and people added meanwhile log in too."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from network.zenoh_config import free_port
from tests.support import TEST_ENV
from tests.support.people import PageClient
from tests.support.servers import running_labelling_server

pytestmark = pytest.mark.slow


def add_labeller(path: Path, name: str) -> str:
    """The invite token printed by ``labelling-server labellers add``."""
    command = [sys.executable, "-m", "labelling_server.cli", "labellers", "add", name, "--file", str(path)]
    printed = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    found = re.search(r"#invite=(\S+)", printed)
    assert found is not None, printed
    return found.group(1)


def test_invited_people_log_in_and_keep_their_session_over_a_restart(tmp_path: Path) -> None:
    labellers = tmp_path / "labellers.toml"
    ada_invite = add_labeller(labellers, "ada")
    port = free_port()  # the same page address after the restart, as in a study
    url = f"http://127.0.0.1:{port}"
    args = ("--types", "rating", "--labellers", str(labellers), "--port", str(port))
    ada = PageClient(url)
    with running_labelling_server(tmp_path / "server", "lab-logins", expert_dir=None, args=args) as server:
        anonymous = PageClient(url)
        assert anonymous.call("GET", "/api/access") == {"mode": "labellers"}
        status, body = anonymous.status_of("POST", "/api/login", {"name": "ada"})
        assert status == 401, body
        assert ada.call("POST", "/api/login", {"invite": ada_invite}) == {"name": "ada"}
        assert "labellers" in server.log() and "may log in" in server.log()
    secret = tmp_path / "server" / "state" / TEST_ENV / "session_secret"
    assert secret.is_file() and secret.stat().st_mode & 0o077 == 0
    bob_invite = add_labeller(labellers, "bob")
    with running_labelling_server(tmp_path / "server", "lab-logins", expert_dir=None, args=args):
        assert ada.call("GET", "/api/queue")["me"] == "ada", "the session outlives the restart"
        bob = PageClient(url)
        assert bob.call("POST", "/api/login", {"invite": bob_invite}) == {"name": "bob"}
        assert bob.call("GET", "/api/queue")["me"] == "bob"
