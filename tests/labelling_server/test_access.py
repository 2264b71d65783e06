"""Who may label: password and invite hashes, the organiser's file (and its subcommand), the modes
without one, and the session secret that survives restarts."""

from __future__ import annotations

import io
import os
import re
import time
from pathlib import Path

import pytest

from labelling_server.access import (
    Access,
    AccessError,
    Labeller,
    LabellerFile,
    Mode,
    hash_password,
    new_invite,
    read_labellers,
    session_secret,
    verify_password,
    write_labellers,
)
from labelling_server.cli import main


def test_passwords_are_salted_scrypt_and_checked() -> None:
    stored = hash_password("correct horse")
    assert stored.startswith("scrypt:16384:8:1:") and "correct" not in stored
    assert stored != hash_password("correct horse"), "a fresh salt each time"
    assert verify_password("correct horse", stored)
    assert not verify_password("correct hors", stored)
    with pytest.raises(ValueError, match="at least 8"):
        hash_password("short")


def test_the_file_holds_hashes_and_is_checked(tmp_path: Path) -> None:
    path = tmp_path / "labellers.toml"
    token, invite = new_invite()
    write_labellers(
        path, {"ada": Labeller("ada", invite=invite), "bo.b": Labeller("bo.b", hash_password("hunter2hunter2"))}
    )
    assert token not in path.read_text() and "hunter2" not in path.read_text()
    assert os.stat(path).st_mode & 0o077 == 0, "owner-only: it holds hashes"
    people = read_labellers(path)
    assert set(people) == {"ada", "bo.b"} and people["ada"].invite == invite
    for text, words in (
        ('[labellers."ada"]\n', "neither a password nor an invite"),
        ('[labellers."a b"]\ninvite = "x"\n', "name"),
        ('[labellers."ada"]\nsecret = "x"\n', "only the keys"),
        ('[labellers."ada"]\npassword = "plain"\n', "scrypt"),
        ("not toml [", "cannot read"),
    ):
        path.write_text(text)
        with pytest.raises(ValueError, match=words):
            read_labellers(path)


def labellers(tmp_path: Path) -> tuple[Access, str, Path]:
    """Ada with an invite, bob with a password."""
    path = tmp_path / "labellers.toml"
    token, invite = new_invite()
    write_labellers(
        path, {"ada": Labeller("ada", invite=invite), "bob": Labeller("bob", hash_password("bob's password"))}
    )
    return Access(LabellerFile(path)), token, path


def test_people_log_in_with_their_own_credentials_only(tmp_path: Path) -> None:
    access, token, _ = labellers(tmp_path)
    assert access.mode is Mode.LABELLERS
    ada = access.login_invite(token)
    bob = access.login("bob", password="bob's password")
    assert (ada.name, bob.name) == ("ada", "bob") and ada.fingerprint != bob.fingerprint
    assert access.check("bob", bob.fingerprint) == "bob"
    for attempt in (
        lambda: access.login("bob", password="wrong password"),
        lambda: access.login("ada", password="anything at all"),  # ada has no password
        lambda: access.login("eve", password="bob's password"),
        lambda: access.login("bob"),
        lambda: access.login_invite(token[:-2] + "xx"),
        lambda: access.check("bob", ada.fingerprint),  # ada's session renamed to bob
        lambda: access.check("eve", "0" * 16),
        lambda: access.check(None, None),
    ):
        with pytest.raises(AccessError) as refused:
            attempt()
        assert refused.value.status == 401


def test_changing_the_file_counts_at_once_and_ends_replaced_sessions(tmp_path: Path) -> None:
    access, token, path = labellers(tmp_path)
    ada = access.login_invite(token)
    new_token, invite = new_invite()
    people = read_labellers(path)
    people["ada"] = Labeller("ada", invite=invite)
    people["cy"] = Labeller("cy", hash_password("cy's password"))
    time.sleep(0.01)
    write_labellers(path, people)
    assert access.login("cy", password="cy's password").name == "cy", "added while the server runs"
    with pytest.raises(AccessError, match="no longer valid"):
        access.check("ada", ada.fingerprint)
    with pytest.raises(AccessError, match="not valid"):
        access.login_invite(token)
    assert access.login_invite(new_token).name == "ada"
    path.write_text("broken [")
    assert access.login("cy", password="cy's password").name == "cy", "a broken edit keeps the last good list"


def test_without_a_file_the_token_or_nothing_is_checked() -> None:
    shared, open_ = Access(token="s3cret"), Access()
    assert (shared.mode, open_.mode) == (Mode.TOKEN, Mode.OPEN)
    ada = shared.login("ada", token="s3cret")
    assert shared.check("ada", ada.fingerprint) == "ada"
    with pytest.raises(AccessError, match="token"):
        shared.login("ada", token="guess")
    with pytest.raises(AccessError):
        open_.check("ada", ada.fingerprint)  # a session of another mode (or token) does not carry over
    assert open_.check("ada", open_.login("ada").fingerprint) == "ada"
    with pytest.raises(AccessError, match="no invite"):
        open_.login_invite("x")
    with pytest.raises(ValueError, match="not both"):
        Access(LabellerFile.__new__(LabellerFile), token="x")


def test_the_session_secret_is_made_once_and_kept(tmp_path: Path) -> None:
    path = tmp_path / "state" / "session_secret"
    secret = session_secret(path)
    assert len(secret) == 64 and os.stat(path).st_mode & 0o077 == 0
    assert session_secret(path) == secret, "a restart keeps the key, so sessions stay valid"
    path.write_text("short")
    with pytest.raises(ValueError, match="shorter"):
        session_secret(path)


def test_the_organiser_adds_lists_and_removes_people(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "labellers.toml"
    assert main(["labellers", "add", "ada", "--file", str(path), "--url", "http://study:8300"]) == 0
    printed = capsys.readouterr().out
    link = re.search(r"http://study:8300/#invite=(\S+)", printed)
    assert link is not None, printed
    access = Access(LabellerFile(path))
    assert access.login_invite(link.group(1)).name == "ada"
    monkeypatch.setattr("sys.stdin", io.StringIO("bob's password\n"))
    assert main(["labellers", "add", "bob", "--password", "--file", str(path)]) == 0
    assert "invite" not in capsys.readouterr().out
    assert access.login("bob", password="bob's password").name == "bob"
    assert main(["labellers", "list", "--file", str(path)]) == 0
    assert capsys.readouterr().out.splitlines() == ["ada: invite link", "bob: password"]
    assert main(["labellers", "remove", "ada", "--file", str(path)]) == 0
    assert set(read_labellers(path)) == {"bob"}
    assert main(["labellers", "remove", "ada", "--file", str(path)]) == 2
    assert main(["labellers", "add", "not a name", "--file", str(path)]) == 2
    assert "name" in capsys.readouterr().err


def test_the_server_refuses_settings_that_would_let_names_be_forged(tmp_path: Path) -> None:
    from labelling_server.cli import configs_from_args

    with pytest.raises(ValueError, match="--labellers"):
        configs_from_args(["--env", "Hopper-v5", "--host", "0.0.0.0", "--token", "x"])
    with pytest.raises(ValueError, match="not both"):
        configs_from_args(["--env", "Hopper-v5", "--labellers", str(tmp_path / "l.toml"), "--token", "x"])
    config, _, _ = configs_from_args(["--env", "Hopper-v5", "--host", "0.0.0.0", "--labellers", "l.toml"])
    assert config.labellers == Path("l.toml")
    assert config.session_secret_path == config.world.env_state_dir / "session_secret"
