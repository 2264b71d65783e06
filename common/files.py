"""Files that are whole or absent: written under a temporary name, flushed to disk, then moved
into place.

``os.replace`` alone is atomic for readers but not durable: after a power cut the rename can reach
the disk before the data, leaving an empty file under the final name. So the data is fsynced
before the rename, and the directory after it (the rename itself is an entry in the directory).
"""

from __future__ import annotations

import logging
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def save_npz(path: Path, *, compressed: bool = False, **arrays: object) -> None:
    """Write ``arrays`` to ``path`` (``.npz``) so that a crash mid-write leaves the previous file whole.

    Args:
        compressed: ``np.savez_compressed`` instead of ``np.savez`` (smaller, slower).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial.npz")
    save = np.savez_compressed if compressed else np.savez
    with open(partial, "wb") as file:
        save(file, **arrays)  # type: ignore[arg-type]
        file.flush()
        os.fsync(file.fileno())
    _move_into_place(partial, path)


def save_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` so that a crash mid-write leaves the previous file whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    with open(partial, "w", encoding="utf-8") as file:
        file.write(text)
        file.flush()
        os.fsync(file.fileno())
    _move_into_place(partial, path)


def _move_into_place(partial: Path, path: Path) -> None:
    os.replace(partial, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def quarantine(path: Path, reason: str) -> Path:
    """Move a state file that failed validation aside (``<name>.quarantined-<UTC time>``), so that
    it is rebuilt and the evidence is kept, and log why."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    aside = path.with_name(f"{path.name}.quarantined-{stamp}")
    os.replace(path, aside)
    log.warning("%s failed validation (%s): moved to %s and rebuilt", path, reason, aside.name)
    return aside
