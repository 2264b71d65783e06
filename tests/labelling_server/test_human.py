"""What people are shown of a real world (Hopper, the shipped experts): clips at real time, the
behaviours to choose among with their sources, and clusters through their real members."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from ground_truth.config import WorldConfig
from ground_truth.world import World
from labelling_server.board import Task, TaskBoard
from labelling_server.human import HumanAnswerer
from labelling_server.label_log import LabelLog
from labelling_server.render import RenderPool
from labelling_server.views import VIEWS
from protocol import DemonstrationQuery, DemonstrationReply, DescriptionQuery, FeedbackType
from simulation.segments import random_segments
from tests.support import TEST_ENV

pytestmark = pytest.mark.slow

CALIBRATION_STEPS = 150


@pytest.fixture(scope="module")
def answerer(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HumanAnswerer]:
    state = tmp_path_factory.mktemp("human")
    config = WorldConfig(TEST_ENV, state_dir=state, n_clusters=8, n_workers=1, calibration_steps=CALIBRATION_STEPS,
                         calibration_segments=10)  # fmt: skip
    world = World.create(config)
    renders = RenderPool(TEST_ENV, render_size=32)
    board = TaskBoard(60.0, LabelLog(Path(state) / "labels.sqlite"))
    human = HumanAnswerer(world, "people", renders, board, tuple(FeedbackType), render_size=32)
    yield human
    human.close()
    renders.close()
    world.close()


def test_clips_carry_the_environments_real_time(answerer: HumanAnswerer) -> None:
    assert answerer.fps == 125.0, "Hopper steps 8 ms of simulated time"
    segment = random_segments(TEST_ENV, 1, 5, seed=2)[0]
    assert answerer.clip(segment.start, segment.actions)["fps"] == 125.0


def test_a_demonstration_offers_behaviours_of_rising_quality_named_by_their_source(answerer: HumanAnswerer) -> None:
    starts = tuple(s.start for s in random_segments(TEST_ENV, 2, 3, seed=8))
    query = DemonstrationQuery("q-demo", TEST_ENV, starts, 20)
    views, private = VIEWS[FeedbackType.DEMONSTRATION].prepare(answerer, query)
    labels = {b.label for b in answerer.offered}
    assert len(labels) == 4 and any("28 % of training" in label for label in labels)
    for view, kept in zip(views, private, strict=True):
        assert {c["source"] for c in view["candidates"]} == labels, "each behaviour once, named"
        actions = [r.actions for r in kept["rollouts"]]
        assert all(not np.array_equal(a, b) for i, a in enumerate(actions) for b in actions[i + 1 :]), "they differ"
        assert len({c["clip"] for c in view["candidates"]}) == 4
    task = Task("t-demo", FeedbackType.DEMONSTRATION, query.query_id, views, private)
    reply = VIEWS[FeedbackType.DEMONSTRATION].reply(answerer, query, task, [{"choice": 2}, None])
    assert isinstance(reply, DemonstrationReply) and reply.demonstrations[1] is None
    chosen = reply.demonstrations[0]
    assert chosen is not None and np.array_equal(chosen.actions, private[0]["rollouts"][2].actions), "as shown"


def test_a_description_shows_members_of_each_cluster_nearest_its_centre(answerer: HumanAnswerer) -> None:
    deadline = time.monotonic() + 240
    sources = 3 + 2 + 1  # the shipped checkpoints and experts, and random actions
    while answerer.members.pairs < sources * CALIBRATION_STEPS:
        assert time.monotonic() < deadline, f"the calibration policies ran again: {answerer.members.pairs} pairs"
        time.sleep(0.2)
    segment = random_segments(TEST_ENV, 1, 30, seed=4)[0]
    views, _ = VIEWS[FeedbackType.DESCRIPTION].prepare(answerer, DescriptionQuery("q-desc", TEST_ENV, (segment,)))
    clusters = views[0]["clusters"]
    assert sum(len(c["steps"]) for c in clusters) == len(segment)
    assert all(c["size"] > 0 for c in clusters)
    members = [m for c in clusters for m in c["members"]]
    assert members and all(1 <= len(c["members"]) <= 2 for c in clusters), "every cluster has pairs to show"
    member = members[0]
    sprite = answerer.renders.get(member["clip"])
    assert sprite is not None and sprite.result(timeout=300).frames == member["steps"] + 1
    assert 0 <= member["mark"] <= member["steps"] and member["fps"] == 125.0
    assert answerer.members.pairs > sources * CALIBRATION_STEPS, "the segment asked about joins the pieces"
    assert answerer.status()["member_pairs"] == answerer.members.pairs
