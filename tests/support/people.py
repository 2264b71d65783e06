"""A scripted person for ``labelling-server``: answers every task over the page's own JSON API.

It is what a person does in the browser, minus the browser: log in, take the next task, load the
clips it shows (so rendering is exercised), and answer each item with a fixed policy.
"""

from __future__ import annotations

import http.cookiejar
import json
import threading
import urllib.error
import urllib.request
from typing import Any


class PageClient:
    """The labelling page's API calls, with the login cookie."""

    def __init__(self, base_url: str) -> None:
        self.base_url = base_url.rstrip("/")
        self._opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))

    def call(self, method: str, path: str, body: Any = None, timeout: float = 150.0) -> Any:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(
            self.base_url + path, data=data, method=method, headers={"Content-Type": "application/json"}
        )
        with self._opener.open(request, timeout=timeout) as response:
            raw = response.read()
            return json.loads(raw) if response.headers.get_content_type() == "application/json" else raw

    def status_of(self, method: str, path: str, body: Any = None) -> tuple[int, Any]:
        """HTTP status and JSON body, also for errors."""
        try:
            return 200, self.call(method, path, body)
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"{}")


def clips_of(view: Any) -> list[str]:
    """Every clip key in an item's view."""
    if isinstance(view, dict):
        found = [view["clip"]] if isinstance(view.get("clip"), str) else []
        return found + [k for v in view.values() for k in clips_of(v)]
    if isinstance(view, list):
        return [k for v in view for k in clips_of(v)]
    return []


def scripted_answer(page: PageClient, task: dict[str, Any], index: int) -> Any:
    """The scripted person's answer to one item (driving first where the item is driven)."""
    item = task["items"][index]
    kind = task["type"]
    if kind == "rating":
        return 7
    if kind in ("comparison", "descriptive_preference"):
        return "first"
    if kind == "description":
        return {"scores": {str(c["cluster_id"]): 5 for c in item["clusters"]}}
    if item.get("drive"):
        path = f"/api/tasks/{task['task_id']}/items/{index}/drive"
        page.call("POST", path, {"action": None})
        for _ in range(min(3, item["horizon"])):
            page.call("POST", path, {"action": item["actions"][1]["index"]})
        return {"drive": True}
    return {"choice": 0}


class ScriptedPerson(threading.Thread):
    """Answers tasks until stopped; ``answered`` counts items, ``errors`` keeps what went wrong."""

    def __init__(self, base_url: str, name: str = "scripted", load_clips: bool = True) -> None:
        super().__init__(daemon=True, name=f"person-{name}")
        self.page = PageClient(base_url)
        self.page.call("POST", "/api/login", {"name": name})
        self.load_clips = load_clips
        self.stop = threading.Event()
        self.answered = 0
        self.errors: list[str] = []

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                task = self.page.call("POST", "/api/next", {})["task"]
                if task is None:
                    self.stop.wait(0.1)
                    continue
                self.answer_task(task)
            except Exception as error:  # recorded for the test to show, then go on
                self.errors.append(f"{type(error).__name__}: {error}")
                self.stop.wait(0.5)

    def answer_task(self, task: dict[str, Any]) -> None:
        for index in range(len(task["items"])):
            if task["answered"][index]:
                continue
            if self.load_clips:
                for clip in clips_of(task["items"][index]):
                    geometry = self.page.call("GET", f"/media/{clip}.json")
                    assert geometry["frames"] >= 1
            answer = scripted_answer(self.page, task, index)
            self.page.call(
                "POST", f"/api/tasks/{task['task_id']}/items/{index}", {"answer": answer, "client_seconds": 0.1}
            )
            self.answered += 1
