"""State files are durable (issue 14): data fsynced before the rename, the directory after it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from common.files import quarantine, save_npz, save_text


def _recording_fsync(monkeypatch: pytest.MonkeyPatch, path: Path) -> list[str]:
    """Record what each fsync flushed (a file's name, or "dir") and whether ``path`` existed yet."""
    synced: list[str] = []
    real = os.fsync

    def fsync(fd: int) -> None:
        kind = "dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file"
        synced.append(f"{kind} (final name {'present' if path.exists() else 'absent'})")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return synced


@pytest.mark.parametrize("write", ["npz", "text"])
def test_data_is_flushed_before_the_rename_and_the_directory_after(
    write: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / ("state.npz" if write == "npz" else "state.toml")
    synced = _recording_fsync(monkeypatch, path)
    if write == "npz":
        save_npz(path, returns=np.arange(3.0))
        with np.load(path) as data:
            assert np.array_equal(data["returns"], np.arange(3.0))
    else:
        save_text(path, "a = 1\n")
        assert path.read_text() == "a = 1\n"
    assert synced == ["file (final name absent)", "dir (final name present)"]
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no partial file left


def test_a_quarantined_file_is_kept_aside_under_a_dated_name(tmp_path: Path) -> None:
    path = tmp_path / "clusters.npz"
    path.write_bytes(b"torn")
    aside = quarantine(path, "not a zip")
    assert not path.exists() and aside.read_bytes() == b"torn"
    assert aside.name.startswith("clusters.npz.quarantined-")
