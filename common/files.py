"""Files that are whole or absent: written under a temporary name, then moved into place."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def save_npz(path: Path, *, compressed: bool = False, **arrays: object) -> None:
    """Write ``arrays`` to ``path`` (``.npz``) so that a crash mid-write leaves the previous file whole.

    Args:
        compressed: ``np.savez_compressed`` instead of ``np.savez`` (smaller, slower).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial.npz")
    save = np.savez_compressed if compressed else np.savez
    save(partial, **arrays)  # type: ignore[arg-type]
    os.replace(partial, path)
