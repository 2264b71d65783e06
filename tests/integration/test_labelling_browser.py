"""End to end in a real headless Chromium: people answer a learner's queries in the labelling page.

A learner-side process (``oracle-ask --parallel``) sends one query of each type to a running
``labelling-server`` over Zenoh; the test opens the page, waits until the rendered clips are on
screen, answers each type by clicking or with the keyboard, and the querying process receives every
answer. A second server on highway-env takes a demonstration and a correction driven with the
arrow keys. Screenshots of each page go to ``LABELLING_SCREENSHOTS`` when it is set (those in
``docs/labelling/`` come from ``docs/labelling/make_screenshots.py``, with the shipped experts).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from network.asker import FeedbackClient
from protocol import FeedbackType
from tests.support import TEST_ENV
from tests.support.browser import chromium
from tests.support.servers import ServerProcess, open_session, running_labelling_server

pytest.importorskip("playwright.sync_api")

ANSWER_TIMEOUT_MS = 120_000
HIGHWAY_ENV = "highway-fast-v0"
SAME_STEP = """() => {
  const [a, b] = [...document.querySelectorAll('#item .clip')].map(c => c.player);
  a.pause(); a.currentTime = 3.5 / a.fps;  // the clock of both (a segment that ended early holds its last frame)
  const shown = [a, b].map(p => [p.currentTime, p.canvas.dataset.frame]);
  a.play();
  return [a.timeline === b.timeline, shown];
}"""
"""Seek a comparison's first clip to step 3: whether both clips are on one clock, and what each shows."""
MEMBER_PAIRS = 7 * 500
"""The calibration policies' pairs (4 checkpoints, 2 experts, random actions; 500 steps each) that
the server runs again for cluster members."""

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium() as launched:
        yield launched


def ask_in_background(server: ServerProcess, env_id: str, types: str, length: int) -> subprocess.Popen[str]:
    command = [sys.executable, "-m", "oracle_server.ask", "--env", env_id, "--connect", server.endpoint]
    command += ["--answerer", server.answerer_id, "--parallel", "--timeout", "300", "--types", types]
    command += ["--length", str(length)]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def screenshot(page: Any, tmp_path: Path, name: str) -> None:
    page.screenshot(path=str(tmp_path / f"{name}.png"), full_page=True)
    target = os.environ.get("LABELLING_SCREENSHOTS")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp_path / f"{name}.png", Path(target) / f"{name}.png")


def log_in(page: Any, server: ServerProcess, name: str) -> None:
    page.goto(server.web_url + "/")
    page.fill("#name", name)
    page.click("#login-form button")
    page.wait_for_selector("#queue:not([hidden])")


def wait_for_item(page: Any, previous: str | None) -> tuple[str, str]:
    """Wait for an item other than ``previous`` and for all its clips; its type and position."""
    page.wait_for_function(
        "prev => { const b = document.getElementById('item'); const id = b.dataset.task + '/' + b.dataset.index;"
        " return b.dataset.type && id !== prev; }",
        arg=previous,
        timeout=ANSWER_TIMEOUT_MS,
    )
    page.wait_for_function(
        "() => [...document.querySelectorAll('#item .clip')].every(c => c.dataset.loaded === 'true')",
        timeout=ANSWER_TIMEOUT_MS,
    )
    box = page.locator("#item")
    return str(box.get_attribute("data-type")), f"{box.get_attribute('data-task')}/{box.get_attribute('data-index')}"


def wait_for_members(server: ServerProcess, timeout_s: float = 120.0) -> None:
    """Until the server has run the calibration policies again (their pairs are cluster members)."""
    with open_session(server) as session:
        client = FeedbackClient(session, server.env_id)
        deadline = time.monotonic() + timeout_s
        pairs = 0
        while pairs < MEMBER_PAIRS:
            assert time.monotonic() < deadline, f"{pairs} pairs of cluster members after {timeout_s} s"
            time.sleep(0.5)
            status = client.status(server.answerer_id)
            pairs = 0 if status is None else int(status.details.get("member_pairs", 0))


def answered_lines(asker: subprocess.Popen[str]) -> dict[str, str]:
    output, _ = asker.communicate(timeout=120)
    types = {t.value for t in FeedbackType}  # one line per answered query (others: the segments, the scale)
    answers = [line for line in output.splitlines() if line.startswith("  ") and line.split()[0] in types]
    lines = {line.split()[0]: line for line in answers}
    assert asker.returncode == 0, output
    return lines


def test_people_answer_all_six_types_in_the_browser(
    browser: Any, tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> None:
    workdir = tmp_path_factory.mktemp("labelling-browser")
    with running_labelling_server(workdir, "lab-browser", expert_dir=tiny_expert_dir) as server:
        wait_for_members(server)
        asker = ask_in_background(
            server, TEST_ENV, "rating,comparison,demonstration,correction,description,descriptive_preference", 20
        )
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        log_in(page, server, "ada")
        screenshot(page, tmp_path, "queue")
        page.click("#start")
        seen: dict[str, int] = {}
        current: str | None = None
        while len(seen) < 6 or sum(seen.values()) < 7:  # the rating query has two items
            kind, current = wait_for_item(page, current)
            if kind not in seen:
                screenshot(page, tmp_path, kind)
            seen[kind] = seen.get(kind, 0) + 1
            rates = page.evaluate("() => [...document.querySelectorAll('#item .clip')].map(b => b.player.playbackRate)")
            fps = page.evaluate("() => [...document.querySelectorAll('#item .clip')].map(b => b.player.fps)")
            assert set(rates) == {1} and set(fps) == {125}, "Hopper's real time: 125 steps a second"
            if kind == "rating":
                page.click("#item button[data-answer='7']")  # clicking
            elif kind == "comparison":
                one_clock, shown = page.evaluate(SAME_STEP)
                assert one_clock and shown[0] == shown[1] and shown[0][1] == "3", shown
                page.keyboard.press("ArrowLeft")  # the keyboard shortcut for "first"
            elif kind in ("demonstration", "correction"):
                assert page.locator("#item .clip").count() >= 3, "the start or original, and behaviours to choose from"
                sources = page.locator("#item .clip .source").all_inner_texts()
                assert len(set(sources)) == len(sources) >= 3 and "random actions" in sources, sources
                assert any(s.startswith("checkpoint") for s in sources), sources
                clips = page.locator("#item .clip:has(.source) canvas").evaluate_all(
                    "cs => cs.map(c => c.dataset.clip)"
                )
                assert len(set(clips)) == len(clips), "every behaviour its own clip"
                page.keyboard.press("1")
            elif kind == "description":
                clusters = page.locator("#item .cluster[data-cluster]").count()
                assert clusters >= 1
                assert page.locator("#item .cluster .members .clip").count() > clusters, "members of the clusters"
                assert page.locator("#item .cluster .about").first.inner_text().endswith("in all")
                for _ in range(clusters):
                    page.keyboard.press("6")
                page.keyboard.press("Enter")
            elif kind == "descriptive_preference":
                page.get_by_role("button", name="Second region is better").click()
            assert page.locator("#error").inner_text() == ""
        page.wait_for_function("() => document.getElementById('title').textContent.startsWith('No query')")
        lines = answered_lines(asker)
        assert set(lines) == {
            "rating",
            "comparison",
            "demonstration",
            "correction",
            "description",
            "descriptive_preference",
        }, lines
        assert lines["rating"].count("rating 7 of") == 2, lines["rating"]
        assert "the first is better" in lines["comparison"], lines["comparison"]
        assert "a demonstration of" in lines["demonstration"], lines["demonstration"]
        assert "a corrected segment of" in lines["correction"], lines["correction"]
        assert "clusters; their judged reward" in lines["description"], lines["description"]
        assert "the second is better (judged region rewards" in lines["descriptive_preference"], lines[
            "descriptive_preference"
        ]
        page.goto(server.web_url + "/")
        page.wait_for_function("() => document.getElementById('mine').textContent.includes('7 items')")
        screenshot(page, tmp_path, "queue_after")


def test_a_person_drives_highway_with_the_keyboard(
    browser: Any, tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> None:
    workdir = tmp_path_factory.mktemp("labelling-highway")
    args = ("--types", "demonstration,correction", "--render-size", "150")
    with running_labelling_server(workdir, "lab-highway", env_id=HIGHWAY_ENV, expert_dir=None, args=args) as server:
        asker = ask_in_background(server, HIGHWAY_ENV, "demonstration,correction", 8)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        log_in(page, server, "grace")
        page.click("#start")
        current: str | None = None
        for _ in range(2):
            kind, current = wait_for_item(page, current)
            assert kind in ("demonstration", "correction")
            page.wait_for_selector("#item .drive img[src^='data:image/jpeg']")
            for key in ("ArrowRight", " ", "ArrowUp"):
                steps = int(page.locator("#item .drive img").get_attribute("data-steps") or 0)
                page.keyboard.press(key)
                page.wait_for_function(
                    f"() => Number(document.querySelector('#item .drive img').dataset.steps) > {steps}"
                    " || document.querySelector('#item .drive .hint').textContent.includes('done')"
                )
            screenshot(page, tmp_path, f"{kind}_highway")
            page.keyboard.press("Enter")
        lines = answered_lines(asker)
        assert "a demonstration of" in lines["demonstration"], lines
        assert "a corrected segment of" in lines["correction"], lines
