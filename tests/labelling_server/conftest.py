"""A labelling web app without a world: a stand-in answerer whose clips are ready-made sprites,
the board, and an organiser's file with two people (ada logs in with a password, bob with an
invite link). Fast enough for unit tests and for the browser tests of the login and undo flows."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI

from labelling_server.access import Access, Labeller, LabellerFile, hash_password, new_invite, write_labellers
from labelling_server.board import BoardError, Task, TaskBoard
from labelling_server.label_log import LabelLog
from labelling_server.render import Sprite, sprite_sheet
from labelling_server.web import create_app
from network.zenoh_config import free_port
from protocol import FeedbackType
from tests.support import TEST_ENV

ADA_PASSWORD = "ada's long password"
CLIP_FPS = 30.0
"""The real time of the stand-in's clips (steps per second)."""


class ReadyClips:
    """Every clip is rendered already: ``FRAMES`` frames of 24x32 px, each brighter than the last."""

    FRAMES = 60

    def __init__(self) -> None:
        frames = [np.full((24, 32, 3), 4 * i, dtype=np.uint8) for i in range(self.FRAMES)]
        self.sprite: Future[Sprite] = Future()
        self.sprite.set_result(sprite_sheet(frames))

    def get(self, key: str) -> Future[Sprite] | None:
        return self.sprite if key.startswith("clip") else None


class StandInAnswerer:
    """What the web app needs of ``HumanAnswerer``: ratings (1-10), comparisons, scores of clusters
    and choices of a behaviour."""

    env_id = TEST_ENV
    feedback_types = (FeedbackType.RATING, FeedbackType.COMPARISON, FeedbackType.DEMONSTRATION,
                      FeedbackType.DESCRIPTION)  # fmt: skip

    def __init__(self) -> None:
        self.renders = ReadyClips()

    def check_answer(self, task: Task, index: int, value: Any) -> Any:
        if value is None or (isinstance(value, int) and 1 <= value <= 10) or value in ("first", "second", "equal"):
            return value
        if isinstance(value, dict) and (isinstance(value.get("choice"), int) or isinstance(value.get("scores"), dict)):
            return value
        raise BoardError(400, f"not an answer: {value!r}")

    def drive(self, task: Task, index: int, action: int | None) -> dict[str, Any]:
        raise BoardError(400, "no drives here")


@dataclass
class Lab:
    """One labelling web app and what is behind it."""

    board: TaskBoard
    access: Access
    secret: str
    bob_invite: str
    labellers_path: Path
    ada_password: str = ADA_PASSWORD
    clip_fps: float = CLIP_FPS
    clip_frames: int = ReadyClips.FRAMES

    def clip(self, key: str, **more: Any) -> dict[str, Any]:
        """A clip as a view shows it (a key starting with ``clip``)."""
        return {"clip": key, "steps": self.clip_frames - 1, "fps": self.clip_fps, **more}

    def app(self, secret: str | None = None) -> FastAPI:
        answerer: Any = StandInAnswerer()  # what the app uses of a HumanAnswerer
        return create_app(answerer, self.board, self.access, secret or self.secret, heartbeat_s=0.5)

    def add(self, query_id: str, items: int = 1, kind: FeedbackType = FeedbackType.RATING, view: Any = None) -> Task:
        """A task of ``items`` items, each shown as ``view`` (default: a clip of ``CLIP_FPS``, or two)."""
        if view is None:
            first, second = self.clip("clip-1"), self.clip("clip-2")
            view = {"first": first, "second": second} if kind is FeedbackType.COMPARISON else first
        return self.board.add(Task(self.board.new_task_id(), kind, query_id, [view] * items, [{}] * items))


@pytest.fixture
def lab(tmp_path: Path) -> Lab:
    path = tmp_path / "labellers.toml"
    token, invite = new_invite()
    write_labellers(path, {"ada": Labeller("ada", hash_password(ADA_PASSWORD)), "bob": Labeller("bob", invite=invite)})
    board = TaskBoard(30.0, LabelLog(tmp_path / "labels.sqlite"), heartbeat_timeout_s=30.0, undo_window_s=3.0)
    return Lab(board, Access(LabellerFile(path)), "k" * 64, token, path)


@pytest.fixture
def served(lab: Lab) -> Iterator[str]:
    """The lab's app on a free loopback port; its address."""
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(lab.app(), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "the web app did not start"
        time.sleep(0.02)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)
