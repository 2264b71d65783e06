"""The page's flows in a real headless Chromium, against the web app with a stand-in answerer (no
world, clips ready): a person logs in with a password or an invite link, undoes an answer before it
reaches the asker, and a page that closes gives its task back; clips play at their real time, at
the speed the person sets, and the two of a comparison on one clock; a description shows its
clusters' members and sizes, a demonstration its behaviours' sources."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import pytest

from protocol import FeedbackType
from tests.support.browser import chromium

if TYPE_CHECKING:  # the fixture's type only
    from tests.labelling_server.conftest import Lab

pytest.importorskip("playwright.sync_api")

WAIT_MS = 20_000

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as launched:
        yield launched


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


# --- playback -------------------------------------------------------------------------------------

PLAYERS = "() => [...document.querySelectorAll('#item .clip')].map(b => b.player)"


def clip_times(page: Any) -> list[float]:
    """Every clip's ``currentTime`` at one instant (seconds of real time)."""
    return [float(t) for t in page.evaluate(f"() => ({PLAYERS})().map(p => p.currentTime)")]


def shown_frames(page: Any) -> list[int]:
    """The frame each clip's canvas shows, once the next animation frame has drawn it."""
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    return [int(f) for f in page.evaluate(f"() => ({PLAYERS})().map(p => p.canvas.dataset.frame)")]


def open_item(page: Any, url: str, password: str, kind: str) -> None:
    log_in_with_password(page, url, "ada", password)
    page.wait_for_selector("#queue:not([hidden])")
    page.click("#start")
    page.wait_for_selector(f"#item[data-type='{kind}']")
    page.wait_for_function("() => [...document.querySelectorAll('#item .clip')].every(c => c.dataset.loaded)")


def test_a_comparisons_two_clips_play_pause_and_seek_together(
    lab: Lab, served: str, new_page: Callable[[], Any]
) -> None:
    lab.add("q-sync", kind=FeedbackType.COMPARISON)
    page = new_page()
    open_item(page, served, lab.ada_password, "comparison")
    frame_s = 1 / lab.clip_fps
    assert page.locator("#item .controls").count() == 1, "one control for both clips"
    assert page.evaluate(f"() => {{ const [a, b] = ({PLAYERS})(); return a.timeline === b.timeline; }}")
    time.sleep(0.4)
    first, second = clip_times(page)
    assert first > 0.2, "both play from the start once loaded"
    assert abs(first - second) < frame_s, "they stay in step while playing"
    a, b = shown_frames(page)
    assert abs(a - b) <= 1, f"the canvases show the same step ({a}, {b})"

    page.click("#item .controls .play")  # pause
    paused = clip_times(page)
    time.sleep(0.2)
    assert clip_times(page) == paused and page.evaluate(f"() => ({PLAYERS})().every(p => p.paused)")
    slider = page.locator("#item .controls input[type=range]")
    slider.evaluate("(s, v) => { s.value = v; s.dispatchEvent(new Event('input')); }", "40")
    first, second = clip_times(page)
    assert abs(first - 40 * frame_s) < frame_s / 2 and abs(first - second) < frame_s, "a seek moves both"
    assert shown_frames(page) == [40, 40]
    assert "step 40 of 59" in page.locator("#item .controls .where").inner_text()

    page.keyboard.press("p")  # play both again
    time.sleep(0.3)
    first, second = clip_times(page)
    assert first != 40 * frame_s and abs(first - second) < frame_s, "they go on together after a seek"


def test_clips_play_at_real_time_unless_the_person_sets_a_speed(
    lab: Lab, served: str, new_page: Callable[[], Any]
) -> None:
    lab.add("q-speed", items=2, kind=FeedbackType.COMPARISON)
    page = new_page()
    open_item(page, served, lab.ada_password, "comparison")
    rates = lambda: page.evaluate(f"() => ({PLAYERS})().map(p => p.playbackRate)")  # noqa: E731
    assert rates() == [1, 1] and page.locator("#speed").input_value() == "1", "real time by default"
    assert "real time: 30 steps/s" in page.locator("#playback").inner_text()
    assert page.evaluate(f"() => ({PLAYERS})().map(p => p.fps)") == [lab.clip_fps] * 2

    def advance(seconds: float) -> float:
        """Clip seconds played over ``seconds`` of the page's clock, from the start."""
        page.locator("#item .controls input[type=range]").evaluate(
            "s => { s.value = 0; s.dispatchEvent(new Event('input')); }"
        )
        before = page.evaluate("() => performance.now()")
        time.sleep(seconds)
        played, now = page.evaluate(f"() => [({PLAYERS})()[0].currentTime, performance.now()]")
        return float(played) / ((now - before) / 1000)

    assert advance(0.5) == pytest.approx(1.0, rel=0.2), "one second of clip per second"
    page.select_option("#speed", "0.5")
    assert rates() == [0.5, 0.5]
    assert advance(0.6) == pytest.approx(0.5, rel=0.2)
    page.keyboard.press("]")
    page.keyboard.press("]")
    assert rates() == [2, 2] and page.locator("#speed").input_value() == "2"
    page.keyboard.press("[")
    assert rates() == [1, 1]
    page.keyboard.press("]")
    page.keyboard.press("ArrowLeft")  # answers the first item
    page.wait_for_selector("#item[data-index='1'] .clip[data-loaded='true']")
    assert rates() == [2, 2], "the speed chosen holds for the next item"


def test_a_description_shows_each_clusters_members_and_size(lab: Lab, served: str, new_page: Callable[[], Any]) -> None:
    members = [lab.clip("clip-m1", steps=12, mark=6), lab.clip("clip-m2", steps=12, mark=4)]
    clusters = [
        {"cluster_id": 3, "steps": [0, 1, 2, 30], "size": 1234, "members": members},
        {"cluster_id": 7, "steps": list(range(3, 30)), "size": 56, "members": members[:1]},
    ]
    task = lab.add("q-described", kind=FeedbackType.DESCRIPTION, view=lab.clip("clip-seg", clusters=clusters))
    page = new_page()
    open_item(page, served, lab.ada_password, "description")
    rows = page.locator("#item .cluster[data-cluster]")
    assert rows.count() == 2
    assert "4 steps here, 1,234 pairs in all" in rows.nth(0).inner_text()
    assert "27 steps here, 56 pairs in all" in rows.nth(1).inner_text()
    keys = rows.nth(0).locator(".clip canvas").evaluate_all("cs => cs.map(c => c.dataset.clip)")
    assert keys == ["clip-seg", "clip-m1", "clip-m2"], "its steps here, then its members"
    assert rows.nth(1).locator(".members .clip").count() == 2
    # the steps here play on their own (frames 0, 1, 2, 30); a member is outlined at its step
    here = rows.nth(0).locator(".clip").first
    here.evaluate("b => b.player.pause()")
    here.evaluate("b => b.player.currentTime = 3.5 / b.player.fps")
    assert (
        here.evaluate("b => { b.player.show(b.player.timeline.time, true); return b.player.canvas.dataset.frame; }")
        == "30"
    )
    widths = rows.nth(0).locator(".clip canvas").evaluate_all("cs => cs.map(c => c.width)")
    assert len(set(widths)) == 1, "members are shown as large as the segment's own steps"
    member = rows.nth(0).locator(".members .clip").nth(2)  # clip-m2, its member at frame 4
    corner = "b => [...b.player.canvas.getContext('2d').getImageData(1, 1, 1, 1).data.slice(0, 3)]"
    member.evaluate("b => { b.player.pause(); b.player.currentTime = 4.5 / b.player.fps; }")
    assert member.evaluate("b => b.player.canvas.dataset.frame") == "4"
    assert member.evaluate(corner) == [255, 152, 0], "the member's own step is outlined"
    member.evaluate("b => { b.player.currentTime = 6.5 / b.player.fps; }")
    assert member.evaluate(corner) != [255, 152, 0], "the steps around it are not"
    for _ in range(2):
        page.keyboard.press("6")
    page.keyboard.press("Enter")
    answers = task.done.result(timeout=10)
    assert answers[0].value == {"scores": {"3": 6, "7": 6}}


def test_a_demonstration_labels_its_behaviours_with_their_sources(
    lab: Lab, served: str, new_page: Callable[[], Any]
) -> None:
    sources = ["random actions", "checkpoint at 28 % of training", "final expert sac_seed1"]
    candidates = [lab.clip(f"clip-b{i}", source=source) for i, source in enumerate(sources)]
    view = {"start": lab.clip("clip-start", steps=0), "candidates": candidates, "horizon": 59}
    task = lab.add("q-demo", kind=FeedbackType.DEMONSTRATION, view=view)
    page = new_page()
    open_item(page, served, lab.ada_password, "demonstration")
    boxes = page.locator("#item .clip:has(.source)")
    assert boxes.locator(".source").all_inner_texts() == sources
    assert boxes.locator("canvas").evaluate_all("cs => cs.map(c => c.dataset.clip)") == [
        "clip-b0",
        "clip-b1",
        "clip-b2",
    ]
    assert boxes.evaluate_all("bs => bs.every(b => b.player.timeline === bs[0].player.timeline)"), "one clock"
    page.keyboard.press("2")
    assert task.done.result(timeout=10)[0].value == {"choice": 1}
