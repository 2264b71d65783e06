"""The labelling web app: pages for people, a small JSON API behind them, and the rendered clips.

Who is asking is in a session cookie signed with the server's secret key (Starlette's
``SessionMiddleware``): it holds the person's name and the fingerprint of the credentials they
logged in with, and ``Access`` checks both on every request, so a hand-made or altered cookie is
refused. Routes (all but the pages, ``/api/access`` and ``/api/login`` need a session):

- ``GET /``: log in, the queue, counts per type; ``GET /label``: the labelling page.
- ``GET /api/access``: how people log in here (``labellers``, ``token`` or ``open``).
- ``POST /api/login`` ``{"name", "password"}``, ``{"name", "token"}``, ``{"name"}`` (by the mode) or
  ``{"invite"}`` (the token of an invite link, ``/#invite=<token>``); ``POST /api/logout``.
- ``GET /api/queue``; ``POST /api/next`` ``{"types": [...]}``: lease the next task of those types
  (the one you hold if it is of them; one of another type goes back to the queue).
- ``GET /api/tasks/{id}``; ``POST /api/tasks/{id}/heartbeat`` (the page, every ``heartbeat_s``);
  ``POST /api/tasks/{id}/items/{i}`` ``{"answer", "client_seconds", "undoable"}`` (``answer: null``
  skips: "can't tell"); ``POST /api/tasks/{id}/items/{i}/undo``; ``POST /api/tasks/{id}/release``
  (also as a beacon when the page closes).
- ``POST /api/tasks/{id}/items/{i}/drive`` ``{"action": int | null}``: keyboard drives.
- ``GET /media/{clip}.json`` (frame geometry, once rendered) and ``GET /media/{clip}.jpg``.

Errors are ``{"detail": message, "code": code}``; a task leased to someone else is 403
``not_your_lease`` and changes nothing. Handlers never block the event loop: waiting for a render
is ``await``ed, and stepping a drive runs in a thread (and a password check too: scrypt is slow on
purpose).
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.middleware.sessions import SessionMiddleware

from labelling_server.access import Access, AccessError
from labelling_server.board import BoardError, Task, TaskBoard
from labelling_server.human import HumanAnswerer
from protocol import FeedbackType
from simulation.registry import spec_of

STATIC = Path(__file__).parent / "static"
RENDER_WAIT_S = 120.0
"""Longest a page waits for a clip to render."""
MAX_BODY_BYTES = 64 * 1024
"""Largest request body (every answer is a few hundred bytes)."""
SESSION_MAX_AGE_S = 14 * 24 * 3600
"""A login lasts two weeks (a study's span) unless the organiser changes the person's credentials."""


class Login(BaseModel):
    name: str | None = None
    password: str | None = None
    token: str | None = None
    invite: str | None = None


class Next(BaseModel):
    types: list[str] | None = None


class Answer(BaseModel):
    answer: Any = None
    client_seconds: float | None = None
    undoable: bool = False
    """The page offers an undo: hold the query's reply for the undo window (scripts leave it out)."""


class Drive(BaseModel):
    action: int | None = None


def create_app(
    answerer: HumanAnswerer,
    board: TaskBoard,
    access: Access,
    secret_key: str,
    session_cookie: str = "labelling_session",
    heartbeat_s: float = 10.0,
) -> FastAPI:
    """The app for one labelling server.

    Args:
        access: who may log in.
        secret_key: signs the session cookies.
        session_cookie: the cookie's name (one per server: browsers share cookies across ports).
        heartbeat_s: how often the page says it is still open.
    """
    app = FastAPI(title="labelling-server", docs_url=None, redoc_url=None)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(
        SessionMiddleware,
        secret_key=secret_key,
        session_cookie=session_cookie,
        max_age=SESSION_MAX_AGE_S,
        same_site="strict",  # no other site's page sends it: no cross-site request forgery
    )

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
        return JSONResponse({"detail": error.message, "code": error.code}, status_code=error.status)

    def person(request: Request) -> str:
        return access.check(request.session.get("name"), request.session.get("credentials"))

    @app.get("/")
    async def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    @app.get("/label")
    async def label() -> FileResponse:
        return FileResponse(STATIC / "label.html")

    @app.get("/api/access")
    async def access_mode() -> dict[str, str]:
        return {"mode": access.mode.value}

    @app.post("/api/login")
    async def login(body: Login, request: Request) -> dict[str, str]:
        if body.invite is not None:
            identity = access.login_invite(body.invite)
        elif body.name is not None:
            identity = await asyncio.to_thread(access.login, body.name, body.password, body.token)
        else:
            raise AccessError("log in with your name, or open your invite link")
        request.session.clear()
        request.session.update({"name": identity.name, "credentials": identity.fingerprint})
        return {"name": identity.name}

    @app.post("/api/logout")
    async def logout(request: Request) -> dict[str, bool]:
        request.session.clear()
        return {"logged_out": True}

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
        return {"task": None if task is None else _task_view(task, heartbeat_s)}

    @app.get("/api/tasks/{task_id}")
    async def get_task(task_id: str, me: str = Depends(person)) -> dict[str, Any]:
        return _task_view(board.get(task_id, me), heartbeat_s)

    @app.post("/api/tasks/{task_id}/heartbeat")
    async def heartbeat(task_id: str, me: str = Depends(person)) -> dict[str, Any]:
        board.get(task_id, me)
        return {"task_id": task_id, "heartbeat_s": heartbeat_s}

    @app.post("/api/tasks/{task_id}/items/{index}")
    async def answer_item(task_id: str, index: int, body: Answer, me: str = Depends(person)) -> dict[str, Any]:
        task = board.get(task_id, me)
        value = answerer.check_answer(task, index, body.answer)
        seconds = body.client_seconds
        if seconds is not None and not (math.isfinite(seconds) and seconds >= 0):
            seconds = None  # a page's clock gave nonsense: keep the server's own measure only
        done = board.answer(task_id, me, index, value, seconds, undoable=body.undoable)
        undo_s = board.undo_window_s if body.undoable else 0.0
        return {"done": done, "next_item": None if done else task.next_item, "undo_s": undo_s}

    @app.post("/api/tasks/{task_id}/items/{index}/undo")
    async def undo(task_id: str, index: int, me: str = Depends(person)) -> dict[str, Any]:
        return _task_view(board.undo(task_id, me, index), heartbeat_s)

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


def _task_view(task: Task, heartbeat_s: float) -> dict[str, Any]:
    return {
        "task_id": task.task_id,
        "type": task.feedback_type.value,
        "query_id": task.query_id,
        "items": task.view,
        "answered": [a is not None for a in task.answers],
        "next_item": task.next_item,
        "heartbeat_s": heartbeat_s,
    }
