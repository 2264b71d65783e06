"""Make the screenshots of this folder: one page per feedback type, as a labeller sees it.

A ``labelling-server`` on Hopper-v5 with the shipped experts (the behaviours to choose among are
its checkpoints) is asked one query of each type about two 50-step segments: the shipped expert
hopping (A), and random actions from the same state (B). Headless Chromium opens the page, waits
until every clip of the item (cluster members included) is on screen, pauses the clips a few steps
in, and saves the page. A second server on highway-fast-v0 gives the keyboard drives (``oracle-ask``
asking). PNGs over ``MAX_BYTES`` are stored with a palette of 256 colours.

    PYTHONPATH=. .venv/bin/python docs/labelling/make_screenshots.py            # into docs/labelling/
    PYTHONPATH=. .venv/bin/python docs/labelling/make_screenshots.py --out /tmp/shots
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from playwright.sync_api import sync_playwright

from experts import SHIPPED_EXPERT_DIR
from experts.loading import ExpertFiles, load_expert
from network.asker import FeedbackClient
from protocol import (
    ComparisonQuery,
    CorrectionQuery,
    DemonstrationQuery,
    DescriptionQuery,
    DescriptivePreferenceQuery,
    Query,
    RatingQuery,
    Segment,
)
from simulation.simulators import make_simulator
from tests.support.servers import ServerProcess, open_session, running_labelling_server

HERE = Path(__file__).parent
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run"]
TYPES = ("rating", "comparison", "demonstration", "correction", "description", "descriptive_preference")
MAX_BYTES = 300_000
WAIT_MS = 600_000
PAUSE_AT_STEP = 12
MEMBER_PAIRS = 6 * 500
"""Pairs of the calibration policies run again before asking: 6 policies (3 checkpoints, 2 experts,
random actions) of the test servers' 500 calibration steps."""


def ask(server: ServerProcess, env_id: str, types: str, length: int) -> subprocess.Popen[str]:
    command = [sys.executable, "-m", "oracle_server.ask", "--env", env_id, "--connect", server.endpoint,
               "--answerer", server.answerer_id, "--parallel", "--timeout", "1200", "--types", types,
               "--length", str(length)]  # fmt: skip
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def hopper_segments(warmup: int = 60, length: int = 50) -> tuple[Segment, Segment]:
    """The shipped expert hopping (A), and random actions from the same state (B)."""
    expert = load_expert(ExpertFiles.find(SHIPPED_EXPERT_DIR, "Hopper-v5").experts[-1])
    sim = make_simulator("Hopper-v5")
    sim.action_space.seed(3)
    obs = sim.reset(seed=3)
    for _ in range(warmup):
        obs, *_ = sim.step(expert.act(obs[None])[0])
    start = sim.snapshot()
    segments = []
    for act in (lambda o: expert.act(o[None])[0], lambda o: sim.action_space.sample()):
        obs = sim.restore(start)
        observations, actions = [], []
        for _ in range(length):
            action = act(obs)
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated = sim.step(action)
            if terminated or truncated:
                break
        segments.append(Segment(np.stack(observations), np.stack(actions).astype(np.float32), start))
    sim.close()
    return segments[0], segments[1]


def ask_hopper(server: ServerProcess) -> threading.Thread:
    """Ask one query of each type about A and B, all at once, in the background."""
    a, b = hopper_segments()
    env = "Hopper-v5"
    queries: list[Query] = [
        RatingQuery("docs-rating", env, segments=(a, b)),
        ComparisonQuery("docs-comparison", env, pairs=((a, b),)),
        DemonstrationQuery("docs-demonstration", env, starts=(a.start,), horizon=len(a)),
        CorrectionQuery("docs-correction", env, segments=(b,)),
        DescriptionQuery("docs-description", env, segments=(a,)),
        DescriptivePreferenceQuery("docs-descriptive-preference", env, pairs=((a, b),)),
    ]

    def run() -> None:
        with open_session(server) as session:
            client = FeedbackClient(session, env)
            # as in a study under way: the calibration policies ran again, their pieces are members
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                status = client.status(server.answerer_id)
                if status is not None and int(status.details.get("member_pairs", 0)) >= MEMBER_PAIRS:
                    break
                time.sleep(2)
            threads = [threading.Thread(target=client.ask, args=(q, server.answerer_id, 1200.0)) for q in queries]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()

    asking = threading.Thread(target=run, daemon=True)
    asking.start()
    return asking


def save(page: Any, out: Path, name: str) -> None:
    path = out / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    if path.stat().st_size > MAX_BYTES:
        Image.open(path).convert("RGB").quantize(256, dither=Image.Dither.NONE).save(path, optimize=True)
    print(f"{path}: {path.stat().st_size // 1000} KB")


def log_in(page: Any, server: ServerProcess, name: str) -> None:
    page.goto(server.web_url + "/")
    page.fill("#name", name)
    page.click("#login-form button")
    page.wait_for_selector("#queue:not([hidden])")


def next_item(page: Any, previous: str | None) -> str:
    page.wait_for_function(
        "prev => { const b = document.getElementById('item'); return b.dataset.type && b.dataset.task + '/' "
        "+ b.dataset.index !== prev; }",
        arg=previous,
        timeout=WAIT_MS,
    )
    page.wait_for_function(
        "() => [...document.querySelectorAll('#item .clip')].every(c => c.dataset.loaded === 'true')",
        timeout=WAIT_MS,
    )
    box = page.locator("#item")
    return f"{box.get_attribute('data-task')}/{box.get_attribute('data-index')}"


def pause_clips(page: Any) -> None:
    """Pause every clip a few steps in: the picture shows bodies in motion, not start states."""
    page.evaluate(
        f"""() => {{ for (const b of document.querySelectorAll('#item .clip')) {{
            const p = b.player; p.pause(); p.currentTime = Math.min({PAUSE_AT_STEP}, p.count - 1) / p.fps;
            p.show(p.timeline.time, true); }} }}"""
    )


def hopper_pages(browser: Any, workdir: Path, out: Path) -> None:
    with running_labelling_server(workdir / "hopper", "lab-docs", expert_dir=SHIPPED_EXPERT_DIR) as server:
        asking = ask_hopper(server)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        log_in(page, server, "ada")
        save(page, out, "queue")
        page.click("#start")
        current: str | None = None
        answered: set[str] = set()
        while answered != set(TYPES):
            current = next_item(page, current)
            kind = str(page.locator("#item").get_attribute("data-type"))
            pause_clips(page)
            if kind not in answered:
                save(page, out, kind)
            answered.add(kind)
            if kind == "description":
                for _ in range(page.locator("#item .cluster[data-cluster]").count()):
                    page.keyboard.press("6")
                page.keyboard.press("Enter")
            else:
                keys = {"rating": "7", "comparison": "ArrowLeft", "descriptive_preference": "ArrowRight"}
                page.keyboard.press(keys.get(kind, "1"))  # behaviour 1 of a demonstration or correction
        asking.join(timeout=600)
        page.goto(server.web_url + "/")
        page.wait_for_function("() => document.getElementById('mine').textContent.includes('items')")
        save(page, out, "queue_after")


def highway_pages(browser: Any, workdir: Path, out: Path) -> None:
    args = ("--types", "demonstration,correction", "--render-size", "150")
    with running_labelling_server(workdir / "highway", "lab-docs-highway", env_id="highway-fast-v0",
                                  expert_dir=None, args=args) as server:  # fmt: skip
        asker = ask(server, "highway-fast-v0", "demonstration,correction", 8)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        log_in(page, server, "grace")
        page.click("#start")
        current: str | None = None
        for _ in range(2):
            current = next_item(page, current)
            kind = str(page.locator("#item").get_attribute("data-type"))
            page.wait_for_selector("#item .drive img[src^='data:image/jpeg']")
            for key in ("ArrowRight", " ", "ArrowUp"):
                steps = int(page.locator("#item .drive img").get_attribute("data-steps") or 0)
                page.keyboard.press(key)
                page.wait_for_function(
                    f"() => Number(document.querySelector('#item .drive img').dataset.steps) > {steps}"
                    " || document.querySelector('#item .drive .hint').textContent.includes('done')"
                )
            pause_clips(page)
            save(page, out, f"{kind}_highway")
            page.keyboard.press("Enter")
        asker.communicate(timeout=600)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=HERE)
    parser.add_argument("--skip-highway", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as workdir, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        hopper_pages(browser, Path(workdir), args.out)
        if not args.skip_highway:
            highway_pages(browser, Path(workdir), args.out)
        browser.close()


if __name__ == "__main__":
    main()
