"""Simulation work shared fairly between askers (issue 14): one asker's large queries used to hold
both workers while another's small query waited behind all of them."""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import Future, wait

import pytest

from common import work
from ground_truth.pool import FairQueue, GroundTruth, GroundTruthPool, _Task
from simulation.segments import random_segments

ENV = "HalfCheetah-v5"
"""Never terminates: each of the large asker's tasks is 1,000 steps, not a fall after 30."""


def _task(asker: str, name: str) -> _Task:
    future: Future[str] = Future()
    return _Task(GroundTruth.info, (name,), {}, future, work.Job(asker))


def test_the_queue_serves_askers_in_turn_and_each_in_order() -> None:
    queue = FairQueue()
    for i in range(3):
        queue.put(_task("big", f"big-{i}"))
    queue.put(_task("small", "small-0"))
    queue.put(_task("small", "small-1"))
    order = []
    while (task := queue.take()) is not None:
        order.append(task.args[0])
    assert order == ["big-0", "small-0", "big-1", "small-1", "big-2"]


def test_an_asker_arriving_while_another_is_served_goes_next() -> None:
    queue = FairQueue()
    for i in range(3):
        queue.put(_task("big", f"big-{i}"))
    first = queue.take()
    queue.put(_task("small", "small-0"))  # arrives while big-0 runs
    second, third = queue.take(), queue.take()
    assert first is not None and second is not None and third is not None
    assert [first.args[0], second.args[0], third.args[0]] == ["big-0", "small-0", "big-1"]


@pytest.fixture(scope="module")
def pool() -> Iterator[GroundTruthPool]:
    created = GroundTruthPool(ENV, [], [], n_workers=2, rtol=1e-5, atol=1e-5)
    yield created
    created.close()


def test_a_small_asker_waits_for_about_one_task_of_a_large_asker_not_for_all(pool: GroundTruthPool) -> None:
    starts = [s.start for s in random_segments(ENV, 40, 2, seed=0)]
    with work.job("large"):  # open while its 40 tasks of 1,000 random steps run
        large = [pool.start_random_rollouts([start], 1000, seed) for seed, start in enumerate(starts)]
        time.sleep(0.2)
        with work.job("small"):
            small = pool.submit(GroundTruth.random_rollouts, starts[:1], 10, 0)
            wait([small], timeout=60)
        still_queued = pool.queued()
        for done in large:
            done()
    assert small.result() and still_queued >= 30, f"{still_queued} of the large asker's 40 tasks were still queued"
