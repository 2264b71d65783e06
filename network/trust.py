"""Which answerers an asker believes.

An answerer id is a name any session can claim, and without access control any session can declare
a queryable on any key: a rogue that declares itself an answerer gets picked like a real one. So an
asker may name the answerers it accepts: by answerer id (``oracle-a``) and, where it knows them, by
the Zenoh id of their sessions (``zid:<hex>``, the ``id`` set in their Zenoh configuration). A reply
from anyone else is refused and logged. The Zenoh id of a reply is the replying session's as the
network reports it; the guarantee against a session that claims both is the router's access control
with TLS or user/password identities (``docs/deployment.md``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from protocol import ProtocolError

log = logging.getLogger(__name__)

ZID_PREFIX = "zid:"


class UntrustedAnswererError(ProtocolError):
    """A reply or a status from an answerer the asker was not told to trust."""


@dataclass(frozen=True)
class TrustedAnswerers:
    """The answerer ids and Zenoh ids an asker accepts (an empty set admits any)."""

    answerer_ids: frozenset[str] = frozenset()
    zenoh_ids: frozenset[str] = frozenset()

    @classmethod
    def parse(cls, entries: Iterable[str]) -> TrustedAnswerers | None:
        """From ``--answerers`` entries (``zid:<hex>`` names a Zenoh id); None if there are none."""
        names = [e.strip() for entry in entries for e in entry.split(",") if e.strip()]
        if not names:
            return None
        zids = {n.removeprefix(ZID_PREFIX).lower() for n in names if n.startswith(ZID_PREFIX)}
        if any(not z for z in zids):
            raise ValueError(f"an empty Zenoh id in --answerers {', '.join(names)}")
        return cls(frozenset(n for n in names if not n.startswith(ZID_PREFIX)), frozenset(zids))

    def admits_id(self, answerer_id: str) -> bool:
        return not self.answerer_ids or answerer_id in self.answerer_ids

    def admits(self, answerer_id: str, zenoh_id: str | None) -> bool:
        """Whether a reply naming ``answerer_id`` from the session ``zenoh_id`` is believed."""
        if not self.admits_id(answerer_id):
            return False
        return not self.zenoh_ids or (zenoh_id is not None and zenoh_id.lower() in self.zenoh_ids)

    def check(self, answerer_id: str, zenoh_id: str | None, what: str) -> None:
        """Raise ``UntrustedAnswererError`` (and log it) unless ``admits``."""
        if not self.admits(answerer_id, zenoh_id):
            message = f"refused {what} from answerer {answerer_id!r} (Zenoh id {zenoh_id}): not in --answerers"
            log.warning(message)
            raise UntrustedAnswererError(message)

    def __str__(self) -> str:
        return ", ".join([*sorted(self.answerer_ids), *(ZID_PREFIX + z for z in sorted(self.zenoh_ids))])
