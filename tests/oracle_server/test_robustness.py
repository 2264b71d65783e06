"""One oracle that no asker can corrupt (issue 14): valid-looking queries that used to poison the
shared rating window and clusters, state files that fail validation, errors blamed on the asker,
costly queries, and simulation workers that die."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import work
from common.files import save_npz
from ground_truth.calibration import N_BINS
from network.answerer import AnswererService, ServiceConfig
from network.asker import FeedbackClient
from network.zenoh_config import free_port, zenoh_config
from oracle_server.oracle import RATING_WINDOW_FILE, Oracle
from protocol import (
    ComparisonQuery,
    ComparisonReply,
    CorrectionQuery,
    DemonstrationQuery,
    DescriptionQuery,
    ErrorCode,
    ErrorReply,
    RatingQuery,
    RatingReply,
    Segment,
)
from protocol.errors import AnswerError
from simulation.segments import random_segments
from simulation.simulators import MujocoSimulator, make_simulator
from tests.support import TEST_ENV
from tests.support.recordings import oracle_config, record


@pytest.fixture(scope="module")
def oracle(tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Oracle]:
    created = Oracle.create(oracle_config(tmp_path_factory.mktemp("robust"), tiny_expert_dir), "robust-test")
    yield created
    created.close()


@pytest.fixture(scope="module")
def sim() -> Iterator[MujocoSimulator]:
    simulator = make_simulator(TEST_ENV)
    assert isinstance(simulator, MujocoSimulator)
    yield simulator
    simulator.close()


def _error(oracle: Oracle, query: object) -> AnswerError:
    with pytest.raises(AnswerError) as caught:
        oracle.answer(query)  # type: ignore[arg-type]
    return caught.value


def _shared_state(oracle: Oracle) -> tuple[np.ndarray, np.ndarray, int]:
    """The rating window's returns and edges, and the cluster buffer's size, once settled."""
    oracle.world.clusters.flush()
    return oracle.window.values(), oracle.window.bins().edges.copy(), oracle.world.clusters.buffered


def _assert_untouched(oracle: Oracle, before: tuple[np.ndarray, np.ndarray, int]) -> None:
    after = _shared_state(oracle)
    assert np.array_equal(after[0], before[0]) and np.array_equal(after[1], before[1]) and after[2] == before[2]


def _edited_start(sim: MujocoSimulator, edit: object, *, seed: int = 3) -> Segment:
    """A one-step segment from a start state changed by ``edit(data)``, recorded as the asker's own
    simulator would record it (so it replays exactly)."""
    sim.action_space.seed(seed)
    sim.reset(seed=seed)
    for _ in range(5):
        sim.step(sim.action_space.sample())
    data = sim.env.unwrapped.data  # type: ignore[attr-defined]
    edit(data)  # type: ignore[operator]
    start = sim.snapshot()
    observation = np.asarray(sim.env.unwrapped._get_obs(), dtype=np.float64)  # type: ignore[attr-defined]
    action = np.zeros(sim.action_space.shape or (), dtype=np.float32)
    sim.step(action)
    return Segment(observations=observation[None], actions=action[None], start=start)


# --- inputs the environment could never produce ------------------------------------------------


@pytest.mark.parametrize("value", [1e6, 3e38, -2.0])
def test_an_action_outside_the_action_space_is_refused_before_it_touches_any_state(
    oracle: Oracle, sim: MujocoSimulator, value: float
) -> None:
    segment = record(sim, seed=1, warmup=3, length=20).segment
    actions = np.array(segment.actions)
    actions[-1, 0] = value  # the last action: no checked observation depends on it, so it replays
    bad = Segment(segment.observations, actions, segment.start)
    before = _shared_state(oracle)
    error = _error(oracle, RatingQuery("bad-action", TEST_ENV, segments=(segment, bad)))
    assert error.code is ErrorCode.ACTION_OUT_OF_RANGE
    assert "item 1" in error.message and "component 0" in error.message
    _assert_untouched(oracle, before)


@pytest.mark.parametrize(
    ("field", "index", "value"),
    [("xfrc_applied", 2 * 6, 4e6), ("qfrc_applied", 0, 1e5), ("ctrl", 1, 7.0)],
)
def test_a_start_state_with_forces_the_environment_never_applies_is_refused(
    oracle: Oracle, sim: MujocoSimulator, field: str, index: int, value: float
) -> None:
    pushed = _edited_start(sim, lambda data: getattr(data, field).flat.__setitem__(index, value))
    before = _shared_state(oracle)
    for query in (
        RatingQuery("pushed", TEST_ENV, segments=(pushed,)),
        DemonstrationQuery("pushed-demo", TEST_ENV, starts=(pushed.start,), horizon=5),
    ):
        error = _error(oracle, query)
        assert error.code is ErrorCode.IMPLAUSIBLE_STATE, error.message
    _assert_untouched(oracle, before)


def test_a_valid_but_implausible_segment_is_answered_and_kept_out_of_the_shared_state(
    oracle: Oracle, sim: MujocoSimulator
) -> None:
    """1e4 m/s forward: no force, replays exactly, but a return no Hopper can earn."""
    fast = _edited_start(sim, lambda data: data.qvel.__setitem__(0, 1e4))
    before, implausible = _shared_state(oracle), oracle.world.implausible_segments
    reply = oracle.answer(RatingQuery("fast", TEST_ENV, segments=(fast,)))
    assert isinstance(reply, RatingReply) and reply.ratings == (N_BINS,)
    _assert_untouched(oracle, before)
    assert oracle.world.implausible_segments == implausible + 1


# --- shared state from disk ------------------------------------------------------------------


def test_poisoned_state_files_are_quarantined_and_rebuilt(tiny_expert_dir: Path, tmp_path: Path) -> None:
    config = oracle_config(tmp_path, tiny_expert_dir)
    Oracle.create(config, "first").close()  # calibration and state on disk
    env_dir = config.world.env_state_dir
    save_npz(env_dir / RATING_WINDOW_FILE, returns=np.array([1.0, 1.3e6]), online_count=1, low=1.0, high=1.3e6)
    with np.load(env_dir / "clusters.npz") as data:
        clusters = dict(data)
    clusters["centers"] = np.full_like(clusters["centers"], np.nan)
    save_npz(env_dir / "clusters.npz", **clusters)
    resumed = Oracle.create(config, "second")
    try:
        assert resumed.window.bins().high < 1e4 and resumed.window.online_count == 0
        assert np.isfinite(resumed.world.cluster_model.centers).all()
        quarantined = sorted(p.name.split(".quarantined-")[0] for p in env_dir.glob("*.quarantined-*"))
        assert quarantined == ["clusters.npz", RATING_WINDOW_FILE]
    finally:
        resumed.close()


# --- cost known up front -----------------------------------------------------------------------


def test_a_query_over_the_cost_cap_is_refused_before_any_work(oracle: Oracle) -> None:
    starts = tuple(s.start for s in random_segments(TEST_ENV, 100, 2, seed=5))
    started = time.perf_counter()
    error = _error(oracle, DemonstrationQuery("huge", TEST_ENV, starts=starts, horizon=1000))
    assert error.code is ErrorCode.QUERY_TOO_COSTLY
    assert "300,000 steps" in error.message and "100,000" in error.message  # 2 experts + random
    assert time.perf_counter() - started < 0.5  # nothing was simulated


# --- errors attributed to whoever made them ----------------------------------------------------


def test_a_reply_the_oracles_own_broken_state_makes_invalid_is_internal_not_bad_request(
    oracle: Oracle, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    config = ServiceConfig(answerer_id="broken-state", listen=(f"tcp/127.0.0.1:{port}",))
    service = AnswererService(oracle, config)
    model = oracle.world.clusters._model
    segment = random_segments(TEST_ENV, 1, 20, seed=9)[0]
    with zenoh.open(zenoh_config("peer", listen=config.listen)) as server_session:
        service.start(server_session)
        try:
            with zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
                client = FeedbackClient(session, TEST_ENV)
                oracle.world.clusters._model = type(model)(  # a bug that left NaN cluster rewards behind
                    model.centers,
                    model.sums_obs,
                    model.sums_act,
                    model.sums_reward * np.nan,
                    model.counts,
                    model.version,
                )
                with caplog.at_level(logging.ERROR, logger="network.answerer"):
                    reply = client.ask(DescriptionQuery("nan-clusters", TEST_ENV, segments=(segment,)), "broken-state")
        finally:
            oracle.world.clusters._model = model
            service.stop()
    assert isinstance(reply, ErrorReply) and reply.code is ErrorCode.INTERNAL, reply
    assert any(record.exc_info for record in caplog.records), "logged without its traceback"


# --- simulation workers that die, and work nobody waits for ------------------------------------


@pytest.fixture(scope="module")
def pooled(tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Oracle]:
    # Fixed bins: answers to the same query id are then the same whatever was asked in between.
    config = oracle_config(tmp_path_factory.mktemp("pooled"), tiny_expert_dir, n_workers=2, rating_window=0)
    created = Oracle.create(config, "pooled")
    yield created
    created.close()


def _worker_pids(oracle: Oracle) -> list[int]:
    executor = oracle.world.pool._executor
    return [p.pid for p in getattr(executor, "_processes", {}).values() if p.is_alive() and p.pid]


def _comparison(seed: int, n: int = 40) -> ComparisonQuery:
    segments = random_segments(TEST_ENV, 2 * n, 50, seed=seed)
    return ComparisonQuery(f"cmp-{seed}", TEST_ENV, pairs=tuple(zip(segments[::2], segments[1::2], strict=True)))


def test_a_killed_worker_is_replaced_and_every_query_is_answered(pooled: Oracle, tiny_expert_dir: Path) -> None:
    expected = {}
    for seed in range(6):
        reply = pooled.answer(_comparison(seed))
        assert isinstance(reply, ComparisonReply)
        expected[seed] = reply
    assert len(_worker_pids(pooled)) == 2
    answers: dict[int, object] = {}

    def ask(seed: int) -> None:
        try:
            answers[seed] = pooled.answer(_comparison(seed))
        except Exception as error:  # recorded, so the assertion below names it
            answers[seed] = error

    threads = [threading.Thread(target=ask, args=(seed,)) for seed in range(6)]
    for thread in threads[:3]:
        thread.start()
    os.kill(_worker_pids(pooled)[0], signal.SIGKILL)  # under load: queries are in flight
    for thread in threads[3:]:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    for seed, answer in answers.items():
        assert isinstance(answer, ComparisonReply), (seed, answer)
        assert answer.preferences == expected[seed].preferences
    assert pooled.world.pool.restarts == 1
    deadline = time.monotonic() + 30
    while pooled.status()["workers_alive"] != 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert pooled.status()["workers_alive"] == 2 and pooled.status()["worker_restarts"] == 1


def test_a_refused_correction_leaves_no_expert_work_behind(pooled: Oracle) -> None:
    good = random_segments(TEST_ENV, 63, 50, seed=11)
    garbage = Segment(good[0].observations + 1.0, good[0].actions, good[0].start)  # does not replay
    with work.job("an asker"):  # as the service opens one around each query
        error = _error(pooled, CorrectionQuery("garbage", TEST_ENV, segments=(garbage, *good)))
    assert error.code is ErrorCode.SEGMENT_DOES_NOT_REPLAY
    # The experts' rollouts were queued beside the replay; with the query refused they are dropped
    # unrun (2 experts x 64 starts of 50 steps: 4 tasks each; a few run before the replay fails),
    # not left to delay the next asker.
    deadline = time.monotonic() + 10
    while pooled.world.pool.queued() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pooled.world.pool.queued() == 0
    assert pooled.world.pool.dropped >= 4
