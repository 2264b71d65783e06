"""The login, undo and closing flows in a real headless Chromium, against the web app with a
stand-in answerer (no world, clips ready): a person logs in with a password or an invite link,
undoes an answer before it reaches the asker, and a page that closes gives its task back."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:  # the fixture's type only
    from tests.labelling_server.conftest import Lab

playwright_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]  # fmt: skip
WAIT_MS = 20_000

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"no Chromium at {CHROMIUM}: .ci/run installs Debian's chromium package")
    with playwright_api.sync_playwright() as p:
        launched = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield launched
        launched.close()


@pytest.fixture
def new_page(browser: Any) -> Iterator[Callable[[], Any]]:
    """Pages of their own browser contexts (cookies), as different people's browsers."""
    contexts: list[Any] = []

    def page() -> Any:
        contexts.append(browser.new_context(viewport={"width": 1100, "height": 800}))
        opened = contexts[-1].new_page()
        opened.set_default_timeout(WAIT_MS)
        return opened

    yield page
    for context in contexts:
        context.close()


def eventually(check: Callable[[], bool], what: str, seconds: float = 10.0) -> None:
    deadline = time.monotonic() + seconds
    while not check():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def log_in_with_password(page: Any, url: str, name: str, password: str) -> None:
    page.goto(url + "/")
    page.fill("#name", name)
    page.fill("#password", password)
    page.click("#login-form button")


def test_a_person_logs_in_with_a_password_or_an_invite_link(lab: Lab, served: str, new_page: Callable[[], Any]) -> None:
    ada = new_page()
    log_in_with_password(ada, served, "ada", "not her password")
    ada.wait_for_function("() => document.getElementById('login-error').textContent.includes('wrong name or password')")
    assert ada.locator("#token").is_hidden(), "no shared token on a server with per-person logins"
    log_in_with_password(ada, served, "ada", lab.ada_password)
    ada.wait_for_selector("#queue:not([hidden])")
    assert ada.locator("#who").inner_text() == "logged in as ada"
    cookie = next(c for c in ada.context.cookies() if c["name"] == "labelling_session")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict", "no script reads it, no other site sends it"

    bob = new_page()
    bob.goto(f"{served}/#invite={lab.bob_invite}")
    bob.wait_for_selector("#queue:not([hidden])")
    assert bob.locator("#who").inner_text() == "logged in as bob"
    assert "invite" not in bob.url, "the token leaves the address bar once used"
    bob.click("#logout")
    bob.wait_for_selector("#login:not([hidden])")
    bob.goto(f"{served}/#invite=made-up-token")
    bob.wait_for_function("() => document.getElementById('login-error').textContent.includes('not valid')")
    assert bob.locator("#queue").is_hidden()


def test_a_person_undoes_an_answer_before_it_reaches_the_asker(
    lab: Lab, served: str, new_page: Callable[[], Any]
) -> None:
    task = lab.add("q-undo", items=1)
    page = new_page()
    log_in_with_password(page, served, "ada", lab.ada_password)
    page.wait_for_selector("#queue:not([hidden])")
    page.click("#start")
    page.wait_for_selector("#item[data-type='rating'] .clip[data-loaded='true']")
    page.keyboard.press("7")
    page.wait_for_selector("#undo:not([hidden])")
    assert "goes to the learner in" in page.locator("#undo-text").inner_text()
    assert not task.done.done(), "the asker has nothing yet"
    page.keyboard.press("u")
    page.wait_for_selector(f"#item[data-task='{task.task_id}'][data-index='0'] .clip[data-loaded='true']")
    assert page.locator("#undo").is_hidden() and page.locator("#error").inner_text() == ""
    page.click("#item button[data-answer='3']")
    answers = task.done.result(timeout=10)
    assert [(a.value, a.person) for a in answers] == [(3, "ada")], "the asker gets the answer given after the undo"
    rows = lab.board.log.rows()
    assert [(r["answer"], r["undone"], r["person"]) for r in rows] == [("7", 1, "ada"), ("3", 0, "ada")]
    page.wait_for_selector("#undo", state="hidden")


def test_a_page_keeps_its_task_while_open_and_gives_it_back_when_closed(
    lab: Lab, served: str, new_page: Callable[[], Any]
) -> None:
    task = lab.add("q-close", items=2)
    page = new_page()
    log_in_with_password(page, served, "ada", lab.ada_password)
    page.wait_for_selector("#queue:not([hidden])")
    page.click("#start")
    page.wait_for_selector("#item[data-type='rating']")
    assert task.lease is not None and task.lease.person == "ada"
    seen = task.lease.seen
    eventually(lambda: task.lease is not None and task.lease.seen > seen, "the page sends heartbeats")
    page.close(run_before_unload=True)
    eventually(lambda: task.lease is None, "closing the page gives the task back")
    assert lab.board.snapshot()["waiting"] == {"rating": 1}
