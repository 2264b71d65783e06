"""Who may label: the organiser's file of labellers, their credentials, and the session secret.

A study's organiser lists the people in a TOML file (``labelling-server labellers add NAME``
writes it), one table per person with a password hash, an invite hash, or both::

    [labellers."ada"]
    password = "scrypt:16384:8:1:<salt>:<key>"
    invite = "sha256:<digest of the invite token>"

Only hashes are stored: passwords with scrypt (a fresh salt each), invite tokens (32 random bytes,
too many to guess) with SHA-256. Every check compares in constant time. A login yields an
``Identity``: the person's name and a fingerprint of their credentials. The web app keeps both in a
signed session cookie and checks the fingerprint on every request, so replacing a person's
credentials or removing them from the file ends their sessions at once.

Without a file, ``Access`` runs in one of two weaker modes, which the server logs: a shared access
token (``--token``: anyone holding it names themselves) or open (no check; loopback only).
"""

from __future__ import annotations

import base64
import enum
import hashlib
import hmac
import logging
import os
import secrets
import threading
import tomllib
from dataclasses import dataclass
from pathlib import Path

from labelling_server.board import BoardError, check_person

log = logging.getLogger("labelling_server.access")

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
"""scrypt's cost (16 MiB, ~50 ms a check): slow for a guesser, quick for one login."""
SCRYPT_MAXMEM = 2**26
"""Most memory a check may take (64 MiB: room for 4x the default cost)."""
MIN_PASSWORD_CHARS = 8
SECRET_BYTES = 32


class AccessError(BoardError):
    """A login or session that is refused (HTTP 401)."""

    def __init__(self, message: str) -> None:
        super().__init__(401, message, code="not_logged_in")


class Mode(enum.Enum):
    """How people prove who they are."""

    LABELLERS = "labellers"
    """Per person: a name and password, or an invite link, from the organiser's file."""
    TOKEN = "token"
    """One access token for everybody; names are not verified."""
    OPEN = "open"
    """Nothing to prove (a study on this machine only)."""


@dataclass(frozen=True)
class Identity:
    """A logged-in person: ``fingerprint`` changes when their credentials do."""

    name: str
    fingerprint: str


# --- hashes ---------------------------------------------------------------------------------------


def hash_password(password: str) -> str:
    """``scrypt:N:r:p:<salt>:<key>`` (base64) of ``password`` with a fresh salt."""
    if len(password) < MIN_PASSWORD_CHARS:
        raise ValueError(f"a password has at least {MIN_PASSWORD_CHARS} characters")
    salt = secrets.token_bytes(16)
    key = hashlib.scrypt(password.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P)
    return f"scrypt:{SCRYPT_N}:{SCRYPT_R}:{SCRYPT_P}:{_b64(salt)}:{_b64(key)}"


def verify_password(password: str, stored: str) -> bool:
    """Whether ``password`` is the one hashed in ``stored`` (constant time in the key)."""
    n, r, p, salt, key = _scrypt_parts(stored)
    given = hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, dklen=len(key), maxmem=SCRYPT_MAXMEM)
    return hmac.compare_digest(given, key)


def new_invite() -> tuple[str, str]:
    """A fresh invite token (for the link) and its hash (for the file)."""
    token = secrets.token_urlsafe(SECRET_BYTES)
    return token, hash_invite(token)


def hash_invite(token: str) -> str:
    # A random 32-byte token needs no salt or stretching: SHA-256 keeps the file from being a key.
    return "sha256:" + hashlib.sha256(token.encode()).hexdigest()


def _scrypt_parts(stored: str) -> tuple[int, int, int, bytes, bytes]:
    parts = stored.split(":")
    if len(parts) != 6 or parts[0] != "scrypt":
        raise ValueError("a password hash is scrypt:N:r:p:<salt>:<key>; write it with `labelling-server labellers add`")
    try:
        n, r, p, salt, key = int(parts[1]), int(parts[2]), int(parts[3]), _unb64(parts[4]), _unb64(parts[5])
    except ValueError:
        raise ValueError("a password hash has integer N, r, p and base64 salt and key") from None
    if n < 2 or n & (n - 1) or r < 1 or p < 1 or 128 * n * r * p > SCRYPT_MAXMEM or len(key) < 16:
        raise ValueError("a password hash has N a power of 2, r and p >= 1 within 64 MiB, and a key of 16+ bytes")
    return n, r, p, salt, key


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).decode().rstrip("=")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


# --- the organiser's file -------------------------------------------------------------------------


@dataclass(frozen=True)
class Labeller:
    """One person of the study, as the organiser's file lists them (hashes only)."""

    name: str
    password: str | None = None
    invite: str | None = None

    def __post_init__(self) -> None:
        try:
            check_person(self.name)
        except BoardError as error:
            raise ValueError(f"labeller {self.name!r}: {error.message}") from None
        if self.password is None and self.invite is None:
            raise ValueError(f"labeller {self.name!r} has neither a password nor an invite")
        if self.password is not None:
            _scrypt_parts(self.password)
        if self.invite is not None and not (self.invite.startswith("sha256:") and len(self.invite) == 71):
            raise ValueError(f"labeller {self.name!r}: an invite hash is sha256:<64 hex digits>")

    @property
    def fingerprint(self) -> str:
        return hashlib.sha256(f"{self.password}|{self.invite}".encode()).hexdigest()[:16]


def read_labellers(path: Path) -> dict[str, Labeller]:
    """The labellers in ``path``.

    Raises:
        ValueError: the file is missing, not TOML, or an entry is malformed (says which).
    """
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"cannot read the labellers file {path}: {error}") from None
    table = data.get("labellers", {})
    if set(data) - {"labellers"} or not isinstance(table, dict):
        raise ValueError(f'{path}: the labellers file holds one [labellers."<name>"] table per person')
    people = {}
    for name, entry in table.items():
        if not isinstance(entry, dict) or set(entry) - {"password", "invite"}:
            raise ValueError(f"{path}: labeller {name!r} has only the keys password and invite")
        try:
            people[name] = Labeller(name, entry.get("password"), entry.get("invite"))
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
    return people


def write_labellers(path: Path, people: dict[str, Labeller]) -> None:
    """Write ``people`` to ``path`` at once (a running server never reads half a file), owner-only."""
    lines = ["# Labellers of this study: written by `labelling-server labellers add`; hashes only.", ""]
    for person in sorted(people.values(), key=lambda p: p.name):
        lines.append(f'[labellers."{person.name}"]')  # names are letters, digits, _ . - only: no escaping
        lines += [f'{key} = "{value}"' for key, value in (("password", person.password), ("invite", person.invite))
                  if value is not None]  # fmt: skip
        lines.append("")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    descriptor = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as file:
        file.write("\n".join(lines))
    os.replace(partial, path)


class LabellerFile:
    """The organiser's file, read again whenever it changes: people added or removed while the
    server runs count at once. A change that does not parse is logged and the last good list kept."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._stamp = self._stat()
        self._people = read_labellers(path)

    def people(self) -> dict[str, Labeller]:
        with self._lock:
            stamp = self._stat()
            if stamp != self._stamp:
                self._stamp = stamp
                try:
                    self._people = read_labellers(self.path)
                    log.info("labellers file %s read again: %d people", self.path, len(self._people))
                except ValueError as error:
                    log.error("%s; keeping the %d labellers read before", error, len(self._people))
            return self._people

    def _stat(self) -> tuple[int, int] | None:
        try:
            status = self.path.stat()
        except OSError:
            return None
        return status.st_mtime_ns, status.st_size


# --- logging in -----------------------------------------------------------------------------------


class Access:
    """Who may log in, and whether a session still stands.

    Args:
        labellers: the organiser's file (per-person logins), or None.
        token: a shared access token (when there is no file), or None: open.
    """

    def __init__(self, labellers: LabellerFile | None = None, token: str | None = None) -> None:
        if labellers is not None and token is not None:
            raise ValueError("give --labellers (a login per person) or --token (one for all), not both")
        self.labellers, self.token = labellers, token
        self.mode = Mode.LABELLERS if labellers else Mode.TOKEN if token else Mode.OPEN

    def login(self, name: str, password: str | None = None, token: str | None = None) -> Identity:
        """Log in with a name (and the password or the shared token, as the mode needs)."""
        name = check_person(name)
        if self.labellers is not None:
            person = self.labellers.people().get(name)
            # One message for an unknown name and a wrong password: the page does not say who exists.
            if person is None or person.password is None or not verify_password(password or "", person.password):
                raise AccessError("wrong name or password (or log in with your invite link)")
            return Identity(name, person.fingerprint)
        if self.token is not None and not hmac.compare_digest((token or "").encode(), self.token.encode()):
            raise AccessError("wrong access token")
        return Identity(name, self._shared_fingerprint())

    def login_invite(self, invite: str) -> Identity:
        """Log in with the token of an invite link."""
        if self.labellers is None:
            raise AccessError("this server has no invite links: log in with your name")
        digest = hash_invite(invite)
        found = None
        for person in self.labellers.people().values():  # every entry compared: the time says nothing
            if person.invite is not None and hmac.compare_digest(person.invite.encode(), digest.encode()):
                found = person
        if found is None:
            raise AccessError("this invite link is not valid (the organiser may have replaced it): ask for a new one")
        return Identity(found.name, found.fingerprint)

    def check(self, name: object, fingerprint: object) -> str:
        """The name of a session's person, if their credentials are still the ones they logged in with."""
        if not isinstance(name, str) or not isinstance(fingerprint, str):
            raise AccessError("log in first")
        if self.labellers is not None:
            person = self.labellers.people().get(name)
            expected = None if person is None else person.fingerprint
        else:
            expected = self._shared_fingerprint()
        if expected is None or not hmac.compare_digest(expected.encode(), fingerprint.encode()):
            raise AccessError("your login is no longer valid (the organiser changed it): log in again")
        return name

    def _shared_fingerprint(self) -> str:
        # Sessions of one mode (or token) do not carry over to another after a restart.
        return "open" if self.token is None else hashlib.sha256(self.token.encode()).hexdigest()[:16]


def session_secret(path: Path) -> str:
    """The key that signs session cookies: read from ``path``, or made and written there (owner-only)
    the first time, so that restarts keep people logged in."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        secret = path.read_text().strip()
        if len(secret) < SECRET_BYTES:
            raise ValueError(f"the session secret in {path} is shorter than {SECRET_BYTES} characters") from None
        return secret
    secret = secrets.token_hex(SECRET_BYTES)
    with os.fdopen(descriptor, "w") as file:
        file.write(secret + "\n")
    log.info("made a new session secret in %s", path)
    return secret
