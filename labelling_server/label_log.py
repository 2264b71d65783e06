"""The answer log of a labelling study: every answered item, who answered it and how long it took.

SQLite, one row per item answer; an answer its person took back keeps its row, marked ``undone``
(analyses want ``WHERE undone = 0``). This is the data a field study needs besides the replies.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from labelling_server.board import ItemAnswer, Task


class LabelLog:
    """Every answered item, with who answered and how long it took (SQLite, thread-safe)."""

    def __init__(self, path: Path | None) -> None:
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(":memory:" if path is None else str(path), check_same_thread=False)
        self._lock = threading.Lock()
        with self._lock, self._db:
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS answers (task_id TEXT, query_id TEXT, feedback_type TEXT, item INTEGER, "
                "person TEXT, answer TEXT, skipped INTEGER, answered_at REAL, seconds REAL, client_seconds REAL, "
                "undone INTEGER NOT NULL DEFAULT 0)"
            )
            columns = {row[1] for row in self._db.execute("PRAGMA table_info(answers)")}
            if "undone" not in columns:  # a log written before undo existed
                self._db.execute("ALTER TABLE answers ADD COLUMN undone INTEGER NOT NULL DEFAULT 0")

    def add(self, task: Task, index: int, answer: ItemAnswer) -> int:
        """Log one answer; its row id."""
        row = (
            task.task_id,
            task.query_id,
            task.feedback_type.value,
            index,
            answer.person,
            json.dumps(answer.value),
            int(answer.value is None),
            time.time(),
            answer.seconds,
            answer.client_seconds,
        )
        with self._lock, self._db:
            cursor = self._db.execute(
                "INSERT INTO answers (task_id, query_id, feedback_type, item, person, answer, skipped, answered_at, "
                "seconds, client_seconds) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                row,
            )
            return int(cursor.lastrowid or 0)

    def mark_undone(self, log_id: int) -> None:
        with self._lock, self._db:
            self._db.execute("UPDATE answers SET undone = 1 WHERE rowid = ?", (log_id,))

    def rows(self) -> list[dict[str, Any]]:
        with self._lock:
            cursor = self._db.execute("SELECT * FROM answers ORDER BY rowid")
            names = [d[0] for d in cursor.description]
            return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]

    def close(self) -> None:
        with self._lock:
            self._db.close()
