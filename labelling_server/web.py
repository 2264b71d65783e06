"""The labelling web app: pages for people, a small JSON API behind them, and the rendered clips.

Routes (all but ``/`` and ``/login`` need the ``labeller`` cookie that logging in sets, and the
access token when the server has one):

- ``GET /``: log in, the queue, counts per type; ``GET /label``: the labelling page.
- ``POST /api/login`` ``{"name", "token"}``; ``GET /api/queue``.
- ``POST /api/next`` ``{"types": [...]}``: lease the next task (or the one you hold).
- ``GET /api/tasks/{id}``; ``POST /api/tasks/{id}/items/{i}`` ``{"answer", "client_seconds"}``
  (``answer: null`` skips: "can't tell"); ``POST /api/tasks/{id}/release``.
- ``POST /api/tasks/{id}/items/{i}/drive`` ``{"action": int | null}``: keyboard drives.
- ``GET /media/{clip}.json`` (frame geometry, once rendered) and ``GET /media/{clip}.jpg``.

Handlers never block the event loop: waiting for a render is ``await``ed, and stepping a drive
runs in a thread.
"""

from __future__ import annotations

import asyncio
import hmac
import math
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from labelling_server.board import BoardError, Task, TaskBoard, check_person
from labelling_server.human import HumanAnswerer
from protocol import FeedbackType
from simulation.registry import spec_of

STATIC = Path(__file__).parent / "static"
RENDER_WAIT_S = 120.0
"""Longest a page waits for a clip to render."""
MAX_BODY_BYTES = 64 * 1024
"""Largest request body (every answer is a few hundred bytes)."""


class Login(BaseModel):
    name: str
    token: str | None = None


class Next(BaseModel):
    types: list[str] | None = None


class Answer(BaseModel):
    answer: Any = None
    client_seconds: float | None = None


class Drive(BaseModel):
    action: int | None = None


def create_app(answerer: HumanAnswerer, board: TaskBoard, token: str | None = None) -> FastAPI:
    """The app for one labelling server (``token``: required of every person when set)."""
    app = FastAPI(title="labelling-server", docs_url=None, redoc_url=None)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.middleware("http")
    async def bounded_bodies(request: Request, call_next: Any) -> Response:
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return JSONResponse({"detail": f"request bodies are at most {MAX_BODY_BYTES} bytes"}, status_code=413)
        if length is None and request.method == "POST" and request.headers.get("transfer-encoding"):
            return JSONResponse({"detail": "send a Content-Length"}, status_code=411)
        response: Response = await call_next(request)
        return response

    @app.exception_handler(BoardError)
    async def board_error(request: Request, error: BoardError) -> JSONResponse:
        return JSONResponse({"detail": error.message}, status_code=error.status)

    def person(request: Request) -> str:
        if token is not None and not hmac.compare_digest(request.cookies.get("token", ""), token):
            raise HTTPException(401, "log in with the access token first")
        name = request.cookies.get("labeller")
        if not name:
            raise HTTPException(401, "log in with your name first")
        return check_person(name)

    @app.get("/")
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    @app.get("/label")
    async def label() -> FileResponse:
        return FileResponse(STATIC / "label.html")

    @app.post("/api/login")
    async def login(body: Login) -> JSONResponse:
        name = check_person(body.name)
        if token is not None and not hmac.compare_digest(body.token or "", token):
            raise HTTPException(401, "wrong access token")
        response = JSONResponse({"name": name})
        response.set_cookie("labeller", name, httponly=True, samesite="strict")
        if token is not None:
            response.set_cookie("token", token, httponly=True, samesite="strict")
        return response

    @app.get("/api/queue")
    async def queue(me: str = Depends(person)) -> dict[str, Any]:
        return {
            **board.snapshot(me),
            "me": me,
            "env_id": answerer.env_id,
            "goal": spec_of(answerer.env_id).goal,
            "types": [t.value for t in answerer.feedback_types],
        }

    @app.post("/api/next")
    async def next_task(body: Next, me: str = Depends(person)) -> dict[str, Any]:
        types = None
        if body.types:
            try:
                types = {FeedbackType(t) for t in body.types}
            except ValueError as error:
                raise HTTPException(400, f"unknown feedback type: {error}") from None
        task = board.take(me, types)
        return {"task": None if task is None else _task_view(task)}

    @app.get("/api/tasks/{task_id}")
    async def get_task(task_id: str, me: str = Depends(person)) -> dict[str, Any]:
        return _task_view(board.get(task_id, me))

    @app.post("/api/tasks/{task_id}/items/{index}")
    async def answer_item(task_id: str, index: int, body: Answer, me: str = Depends(person)) -> dict[str, Any]:
        task = board.get(task_id, me)
        value = answerer.check_answer(task, index, body.answer)
        seconds = body.client_seconds
        if seconds is not None and not (math.isfinite(seconds) and seconds >= 0):
            seconds = None  # a page's clock gave nonsense: keep the server's own measure only
        done = board.answer(task_id, me, index, value, seconds)
        return {"done": done, "next_item": None if done else task.next_item}

    @app.post("/api/tasks/{task_id}/release")
    async def release(task_id: str, me: str = Depends(person)) -> dict[str, Any]:
        board.release(task_id, me)
        return {"released": task_id}

    @app.post("/api/tasks/{task_id}/items/{index}/drive")
    async def drive(task_id: str, index: int, body: Drive, me: str = Depends(person)) -> dict[str, Any]:
        task = board.get(task_id, me)
        return await asyncio.to_thread(answerer.drive, task, index, body.action)

    @app.get("/media/{clip}.json")
    async def clip_geometry(clip: str, me: str = Depends(person)) -> dict[str, int]:
        sprite = await _rendered(clip)
        return sprite.geometry()

    @app.get("/media/{clip}.jpg")
    async def clip_image(clip: str, me: str = Depends(person)) -> Response:
        sprite = await _rendered(clip)
        return Response(sprite.jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400"})

    async def _rendered(clip: str) -> Any:
        future = answerer.renders.get(clip)
        if future is None:
            raise HTTPException(404, f"no clip {clip!r}")
        try:
            # shielded: a page that gives up must not cancel the render that others share
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), RENDER_WAIT_S)
        except TimeoutError:
            raise HTTPException(504, f"clip {clip} is still rendering") from None
        except Exception as error:
            raise HTTPException(500, f"clip {clip} could not be rendered: {error}") from None

    return app


def _task_view(task: Task) -> dict[str, Any]:
    return {
        "task_id": task.task_id,
        "type": task.feedback_type.value,
        "query_id": task.query_id,
        "items": task.view,
        "answered": [a is not None for a in task.answers],
        "next_item": task.next_item,
    }
