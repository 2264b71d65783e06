"""The oracle's answers to the six feedback types, checked against the oracle's own ground truth."""

from __future__ import annotations

import dataclasses
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController

from oracle_server.ask import one_query_per_type
from oracle_server.config import DescriptivePreferenceVariant, OracleConfig
from oracle_server.oracle import HANDLERS, Oracle
from oracle_server.teacher import TeacherConfig
from protocol import (
    Backend,
    ComparisonQuery,
    ComparisonReply,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    ErrorCode,
    FeedbackType,
    Preference,
    RatingQuery,
    RatingReply,
    Segment,
    SimState,
    encode,
)
from protocol.errors import AnswerError
from simulation.segments import discounted_return, random_segments
from simulation.simulators import MujocoSimulator, make_simulator, replay
from tests.support import TEST_ENV
from tests.support.recordings import oracle_config, true_return, truncated, with_observations, with_world

# --- fixtures ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def oracle(tiny_expert_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Oracle]:
    """A noiseless oracle with the two tiny experts (shared: tests read its bins right before asking)."""
    created = Oracle.create(oracle_config(tmp_path_factory.mktemp("oracle"), tiny_expert_dir), "oracle-test")
    yield created
    created.close()


@pytest.fixture(scope="module")
def sim() -> Iterator[MujocoSimulator]:
    simulator = make_simulator(TEST_ENV)
    yield simulator
    simulator.close()


@pytest.fixture(scope="module")
def segments() -> list[Segment]:
    """Eight segments of random behaviour (several end early: random Hopper falls)."""
    return random_segments(TEST_ENV, 8, 50, seed=0)


@pytest.fixture(scope="module")
def demonstrations(oracle: Oracle, segments: list[Segment]) -> tuple[Segment, ...]:
    """The experts' behaviour from the random segments' starts."""
    reply = oracle.answer(
        DemonstrationQuery("fixture-demos", TEST_ENV, starts=tuple(s.start for s in segments), horizon=50)
    )
    assert isinstance(reply, DemonstrationReply)
    assert all(d is not None for d in reply.demonstrations)
    return tuple(d for d in reply.demonstrations if d is not None)


def _ask(oracle: Oracle, query: object) -> object:
    """Answer, then wait for the cluster thread, so that the next query sees a settled model."""
    reply = oracle.answer(query)  # type: ignore[arg-type]
    oracle.world.clusters.flush()
    return reply


def _error(oracle: Oracle, query: object) -> AnswerError:
    with pytest.raises(AnswerError) as caught:
        oracle.answer(query)  # type: ignore[arg-type]
    return caught.value


def _perturbed(segment: Segment, step: int = 2) -> Segment:
    observations = np.array(segment.observations)
    observations[step, 0] += 0.01
    return with_observations(segment, observations)


# --- every type ----------------------------------------------------------------------------------


def test_every_type_answers_with_its_reply_type_and_item_count(oracle: Oracle, segments: list[Segment]) -> None:
    a, b, c = segments[1], segments[2], segments[4]
    cases = [
        (RatingQuery("all-rating", TEST_ENV, segments=(a, b, c)), RatingReply, "ratings", 3),
        (ComparisonQuery("all-comparison", TEST_ENV, pairs=((a, b), (b, c))), ComparisonReply, "preferences", 2),
        (DemonstrationQuery("all-demo", TEST_ENV, starts=(a.start, b.start, c.start), horizon=7), DemonstrationReply,
         "demonstrations", 3),
        (CorrectionQuery("all-correction", TEST_ENV, segments=(a, b, c)), CorrectionReply, "corrections", 3),
        (DescriptionQuery("all-description", TEST_ENV, segments=(a, b, c)), DescriptionReply, "descriptions", 3),
        (DescriptivePreferenceQuery("all-descpref", TEST_ENV, pairs=((a, b), (c, a))), DescriptivePreferenceReply,
         "preferences", 2),
    ]  # fmt: skip
    answered_before = dict(oracle.status()["answered"])  # type: ignore[call-overload]
    for query, reply_type, field, count in cases:
        reply = _ask(oracle, query)
        assert type(reply) is reply_type, query.feedback_type
        assert reply.query_id == query.query_id and reply.answerer == "oracle-test"  # type: ignore[attr-defined]
        items = getattr(reply, field)
        assert len(items) == count and all(item is not None for item in items), query.feedback_type
    answered = oracle.status()["answered"]
    for feedback_type in FeedbackType:
        assert answered[feedback_type.value] == answered_before.get(feedback_type.value, 0) + 1  # type: ignore[index]
    assert oracle.feedback_types == tuple(FeedbackType)


# --- ratings -------------------------------------------------------------------------------------


def test_rating_is_the_bin_of_the_replayed_discounted_return(
    oracle: Oracle, sim: MujocoSimulator, segments: list[Segment], demonstrations: tuple[Segment, ...]
) -> None:
    asked = (*segments, *demonstrations)
    oracle.world.clusters.flush()
    bins = oracle.window.bins()
    reply = _ask(oracle, RatingQuery("rating-bins", TEST_ENV, segments=asked))
    assert isinstance(reply, RatingReply)
    expected = [bins.rating(true_return(sim, s, oracle.world.calibration.gamma)) for s in asked]
    assert list(reply.ratings) == expected
    assert all(isinstance(r, int) and 1 <= r <= 10 for r in reply.ratings)
    assert len(set(expected)) >= 3, "random and expert segments should spread over the scale"
    # The experts' behaviour rates at least as high as the random behaviour from the same start.
    assert all(
        reply.ratings[len(segments) + i] >= reply.ratings[i]  # type: ignore[operator]
        for i in range(len(segments))
        if len(segments[i]) > 1
    )


def test_rating_bins_follow_the_queried_segments(oracle: Oracle, sim: MujocoSimulator, segments: list[Segment]) -> None:
    gamma = oracle.world.calibration.gamma
    before = oracle.status()
    _ask(oracle, RatingQuery("follow-rating", TEST_ENV, segments=tuple(segments[:3])))
    _ask(oracle, ComparisonQuery("follow-comparison", TEST_ENV, pairs=((segments[3], segments[4]),)))
    _ask(oracle, CorrectionQuery("follow-correction", TEST_ENV, segments=(segments[5],)))
    _ask(oracle, DescriptionQuery("follow-description", TEST_ENV, segments=(segments[0],)))  # no return
    after = oracle.status()
    assert after["rating_online_returns"] == before["rating_online_returns"] + 6  # type: ignore[operator]
    assert after["rating_window"] == before["rating_window"] + 6  # type: ignore[operator]
    expected = [true_return(sim, s, gamma) for s in segments[:6]]
    np.testing.assert_allclose(oracle.window.values()[-6:], expected, rtol=1e-6, atol=1e-6)


def test_a_failed_query_does_not_feed_the_bins(oracle: Oracle, segments: list[Segment]) -> None:
    before = oracle.status()["rating_online_returns"]
    _error(oracle, RatingQuery("failed-rating", TEST_ENV, segments=(segments[1], _perturbed(segments[1]))))
    assert oracle.status()["rating_online_returns"] == before


# --- comparisons ---------------------------------------------------------------------------------


def test_a_segment_compared_with_itself_is_equal(oracle: Oracle, segments: list[Segment]) -> None:
    pairs = tuple((s, s) for s in segments[:5])
    reply = _ask(oracle, ComparisonQuery("self-comparison", TEST_ENV, pairs=pairs))
    assert isinstance(reply, ComparisonReply)
    assert reply.preferences == (Preference.EQUAL,) * 5
    descriptive = _ask(oracle, DescriptivePreferenceQuery("self-descpref", TEST_ENV, pairs=pairs))
    assert isinstance(descriptive, DescriptivePreferenceReply)
    assert [p.preference for p in descriptive.preferences if p is not None] == [Preference.EQUAL] * 5


def test_with_a_tie_window_equal_is_measured_against_the_segments_compared(
    tiny_expert_dir: Path, tmp_path: Path, sim: MujocoSimulator, segments: list[Segment]
) -> None:
    """``--tie-window``: "equal" below 10 % of the std of the segments compared (the query's own
    while the window is empty), not of the calibration's experts; the window persists with the
    rating window."""
    config = oracle_config(tmp_path, tiny_expert_dir, teacher=TeacherConfig(tie_window=100))
    oracle = Oracle.create(config, "tie-window-test")
    gamma, bins = oracle.world.calibration.gamma, oracle.window.bins()
    try:
        # random pairs, and random segments against themselves a few steps shorter: small gaps
        for cut in range(1, 8):
            pairs = (*zip(segments[0::2], segments[1::2], strict=True),
                     *((s, truncated(s, len(s) - cut)) for s in segments[:4]))  # fmt: skip
            values = np.array([true_return(sim, s, gamma) for pair in pairs for s in pair])
            scale = float(np.clip(values, bins.low, bins.high).std())
            gaps = np.abs(values[0::2] - values[1::2])
            if ((gaps >= 0.1 * scale) & (gaps < 0.1 * bins.std)).any():
                break  # a pair that only the segments' own std can tell apart
        else:
            pytest.fail("no pair that the calibration's std calls equal and the compared segments' does not")
        assert 0 < scale < bins.std  # random behaviour spreads less than the experts of every quality
        reply = _ask(oracle, ComparisonQuery("tie-window", TEST_ENV, pairs=pairs))
        assert isinstance(reply, ComparisonReply)
        for (first, second), preference in zip(values.reshape(-1, 2), reply.preferences, strict=True):
            if abs(first - second) < 0.1 * scale:
                assert preference is Preference.EQUAL
            else:
                assert preference is (Preference.FIRST if first > second else Preference.SECOND)
        np.testing.assert_allclose(oracle.compared.values(), values, rtol=1e-6)  # type: ignore[union-attr]
        assert oracle.status()["tie_window"] == 100
    finally:
        oracle.close()
    reopened = Oracle.create(config, "tie-window-reopened")
    try:
        np.testing.assert_allclose(reopened.compared.values(), values, rtol=1e-6)  # type: ignore[union-attr]
    finally:
        reopened.close()


def test_comparison_prefers_the_expert_over_random_behaviour(
    oracle: Oracle, sim: MujocoSimulator, segments: list[Segment], demonstrations: tuple[Segment, ...]
) -> None:
    gamma = oracle.world.calibration.gamma
    pairs = tuple(zip(demonstrations, segments, strict=True))
    oracle.world.clusters.flush()
    scale = 0.1 * oracle.window.bins().std
    forward = _ask(oracle, ComparisonQuery("expert-vs-random", TEST_ENV, pairs=pairs))
    backward = _ask(oracle, ComparisonQuery("random-vs-expert", TEST_ENV, pairs=tuple((b, a) for a, b in pairs)))
    assert isinstance(forward, ComparisonReply) and isinstance(backward, ComparisonReply)
    clear = 0
    for i, (demo, random) in enumerate(pairs):
        difference = true_return(sim, demo, gamma) - true_return(sim, random, gamma)
        if difference > 2 * scale:
            clear += 1
            assert forward.preferences[i] is Preference.FIRST, i
            assert backward.preferences[i] is Preference.SECOND, i
        elif abs(difference) < 0.5 * scale:
            assert forward.preferences[i] is backward.preferences[i] is Preference.EQUAL, i
    assert clear >= 4, "the tiny experts should clearly beat random behaviour from most starts"


# --- demonstrations ------------------------------------------------------------------------------


def test_a_demonstration_starts_at_the_given_state_and_replays_exactly(
    oracle: Oracle, sim: MujocoSimulator, segments: list[Segment], demonstrations: tuple[Segment, ...]
) -> None:
    for segment, demo in zip(segments, demonstrations, strict=True):
        assert demo.start.elapsed_steps == segment.start.elapsed_steps
        assert np.array_equal(demo.start.physics, segment.start.physics)  # type: ignore[arg-type]
        assert np.array_equal(demo.observations[0], segment.observations[0])
        rewards = replay(sim, demo, rtol=0.0, atol=0.0)  # beta = 0: the expert's behaviour, untouched
        assert 1 <= len(rewards) <= 50
        if len(demo) < 50:  # only an episode's end stops a demonstration early
            sim.restore(demo.start)
            ends = [any(sim.step(a)[2:]) for a in demo.actions]
            assert ends[-1] and not any(ends[:-1])
    assert any(len(d) == 50 for d in demonstrations)


def test_a_demonstration_is_at_most_horizon_steps(oracle: Oracle, segments: list[Segment]) -> None:
    reply = _ask(oracle, DemonstrationQuery("short-demo", TEST_ENV, starts=(segments[1].start,), horizon=6))
    assert isinstance(reply, DemonstrationReply)
    demo = reply.demonstrations[0]
    assert demo is not None and len(demo) == 6


# --- corrections ---------------------------------------------------------------------------------


def test_a_correction_is_returned_only_when_it_beats_the_original(
    oracle: Oracle, sim: MujocoSimulator, segments: list[Segment]
) -> None:
    gamma = oracle.world.calibration.gamma
    reply = _ask(oracle, CorrectionQuery("correct-random", TEST_ENV, segments=tuple(segments)))
    assert isinstance(reply, CorrectionReply) and len(reply.corrections) == len(segments)
    found = 0
    for segment, correction in zip(segments, reply.corrections, strict=True):
        assert correction is not None
        if correction.segment is None:
            continue
        found += 1
        corrected = correction.segment
        assert np.array_equal(corrected.observations[0], segment.observations[0])
        assert corrected.start.elapsed_steps == segment.start.elapsed_steps
        assert np.array_equal(corrected.start.physics, segment.start.physics)  # type: ignore[arg-type]
        assert len(corrected) <= len(segment)
        assert true_return(sim, corrected, gamma, exact=True) > true_return(sim, segment, gamma)
    assert found >= 4, "random behaviour should be correctable from most starts"


def test_correcting_the_experts_own_demonstration_finds_nothing_better(
    oracle: Oracle, demonstrations: tuple[Segment, ...]
) -> None:
    reply = _ask(oracle, CorrectionQuery("correct-expert", TEST_ENV, segments=demonstrations))
    assert isinstance(reply, CorrectionReply)
    assert [c is not None and c.found for c in reply.corrections] == [False] * len(demonstrations)


def test_a_correction_is_the_best_expert_behaviour_over_the_segments_own_length(
    oracle: Oracle, sim: MujocoSimulator
) -> None:
    gamma = oracle.world.calibration.gamma
    candidates = random_segments(TEST_ENV, 30, 50, seed=0)
    long_one = next(s for s in candidates if len(s) == 50)
    starts = [s.start for s in candidates]
    experts = range(len(oracle.world.info.expert_names))
    rollouts = [oracle.world.pool.expert_rollouts(e, starts, 50)() for e in experts]
    margin = oracle.config.teacher.equal_fraction * oracle.window.bins().std  # what a correction must beat
    case = None
    for i, segment in enumerate(candidates):
        for length in range(5, len(segment) + 1, 5):
            over_50 = [discounted_return(r[i].rewards, gamma) for r in rollouts]
            over_length = [discounted_return(r[i].rewards[:length], gamma) for r in rollouts]
            chosen = int(np.argmax(over_50))
            original = true_return(sim, truncated(segment, length), gamma)
            if max(over_length) - over_length[chosen] > 0.5 and original < over_length[chosen] - 0.5 - margin:
                case = (truncated(segment, length), max(over_length))
                break
        if case:
            break
    if case is None:
        pytest.skip("no start where the experts' ranking over a short length differs from over 50 steps")
    short, best = case
    alone = _ask(oracle, CorrectionQuery("correct-short-alone", TEST_ENV, segments=(short,)))
    together = _ask(oracle, CorrectionQuery("correct-short-with-long", TEST_ENV, segments=(short, long_one)))
    assert isinstance(alone, CorrectionReply) and isinstance(together, CorrectionReply)
    alone_segment = alone.corrections[0].segment  # type: ignore[union-attr]
    assert alone_segment is not None
    assert true_return(sim, alone_segment, gamma, exact=True) == pytest.approx(best, abs=0.1)
    together_segment = together.corrections[0].segment  # type: ignore[union-attr]
    assert together_segment is not None
    assert true_return(sim, together_segment, gamma, exact=True) == pytest.approx(best, abs=0.1)


# --- descriptions --------------------------------------------------------------------------------


def test_a_description_assigns_every_step_and_describes_every_assigned_cluster(
    oracle: Oracle, segments: list[Segment]
) -> None:
    oracle.world.clusters.flush()
    model = oracle.world.clusters.model
    asked = tuple(segments[:4])
    reply = _ask(oracle, DescriptionQuery("describe", TEST_ENV, segments=asked))
    assert isinstance(reply, DescriptionReply)
    mean_rewards = model.mean_rewards()
    for segment, description in zip(asked, reply.descriptions, strict=True):
        assert description is not None
        assert description.assignments.shape == (len(segment),)
        assert np.array_equal(
            description.assignments, oracle.world.clusters.assign(segment.observations, segment.actions, model)
        )
        ids = [c.cluster_id for c in description.clusters]
        assert ids == sorted(set(description.assignments.tolist()))
        for cluster in description.clusters:
            assert cluster.reward == pytest.approx(mean_rewards[cluster.cluster_id])  # beta = 0
            assert cluster.size == model.counts[cluster.cluster_id]
            assert cluster.mean_observation.shape == (11,) and cluster.mean_action.shape == (3,)
            members = model.counts[cluster.cluster_id]
            np.testing.assert_allclose(cluster.mean_observation, model.sums_obs[cluster.cluster_id] / members)
        assert description.reward == pytest.approx(np.mean(mean_rewards[description.assignments]))


def test_a_descriptive_preference_follows_the_region_rewards(
    oracle: Oracle, segments: list[Segment], demonstrations: tuple[Segment, ...]
) -> None:
    pairs = tuple(zip(demonstrations[:5], segments[:5], strict=True))
    oracle.world.clusters.flush()
    scale = float(oracle.world.clusters.model.mean_rewards().std())
    reply = _ask(oracle, DescriptivePreferenceQuery("descpref", TEST_ENV, pairs=pairs))
    assert isinstance(reply, DescriptivePreferenceReply)
    for item in reply.preferences:
        assert item is not None
        assert (item.first_cluster, item.second_cluster) == (None, None)  # the regions, by default
        difference = item.first.reward - item.second.reward
        if abs(difference) < 0.1 * scale:
            assert item.preference is Preference.EQUAL
        else:
            assert item.preference is (Preference.FIRST if difference > 0 else Preference.SECOND)
    assert oracle.status()["descriptive_preference"] == "regions"


def test_a_descriptive_preference_between_sampled_clusters_follows_the_two_named_clusters(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[Segment], demonstrations: tuple[Segment, ...]
) -> None:
    config = oracle_config(tmp_path, tiny_expert_dir)
    sampled = Oracle.create(
        dataclasses.replace(config, descriptive_preference=DescriptivePreferenceVariant.SAMPLED_CLUSTERS), "sampled"
    )
    try:
        assert sampled.status()["descriptive_preference"] == "sampled-clusters"
        pairs = tuple(zip(demonstrations[:5], segments[:5], strict=True))
        sampled.world.clusters.flush()
        model = sampled.world.clusters.model
        reply = sampled.answer(DescriptivePreferenceQuery("descpref-sampled", TEST_ENV, pairs=pairs))
        assert isinstance(reply, DescriptivePreferenceReply)
        scale = float(model.mean_rewards().std())
        named = []
        for item in reply.preferences:
            assert item is not None and item.first_cluster is not None and item.second_cluster is not None
            assert item.first_cluster in item.first.cluster_ids and item.second_cluster in item.second.cluster_ids
            named += [(item.first, item.first_cluster), (item.second, item.second_cluster)]
            # beta 0: each named cluster's judged reward is its members' mean reward
            first, second = model.mean_rewards()[[item.first_cluster, item.second_cluster]]
            assert item.rewards == (pytest.approx(first), pytest.approx(second))
            if abs(first - second) < 0.1 * scale:
                assert item.preference is Preference.EQUAL
            else:
                assert item.preference is (Preference.FIRST if first > second else Preference.SECOND)
        # drawn among each description's clusters, not always the same one of them
        assert len({description.row(cluster) for description, cluster in named if len(description.cluster_ids) > 1}) > 1
    finally:
        sampled.close()


# --- errors --------------------------------------------------------------------------------------


def test_a_query_about_another_env_is_refused(oracle: Oracle, segments: list[Segment]) -> None:
    error = _error(oracle, RatingQuery("other-env", "Walker2d-v5", segments=(segments[1],)))
    assert error.code is ErrorCode.WRONG_ENVIRONMENT
    assert TEST_ENV in error.message and "Walker2d-v5" in error.message


@pytest.mark.parametrize("query_type", [RatingQuery, CorrectionQuery, DescriptionQuery])
def test_a_segment_that_does_not_replay_is_refused_by_its_item_index(
    oracle: Oracle, segments: list[Segment], query_type: type
) -> None:
    asked = (segments[1], segments[2], _perturbed(segments[4]))
    error = _error(oracle, query_type(f"bad-{query_type.feedback_type.value}", TEST_ENV, segments=asked))
    assert error.code is ErrorCode.SEGMENT_DOES_NOT_REPLAY
    assert re.search(r"\bitem 2\b", error.message) and "observation 2 does not replay" in error.message


@pytest.mark.parametrize("query_type", [ComparisonQuery, DescriptivePreferenceQuery])
def test_a_pair_that_does_not_replay_is_refused(oracle: Oracle, segments: list[Segment], query_type: type) -> None:
    pairs = ((segments[1], segments[2]), (segments[4], _perturbed(segments[1])))
    error = _error(oracle, query_type(f"bad-pair-{query_type.feedback_type.value}", TEST_ENV, pairs=pairs))
    assert error.code is ErrorCode.SEGMENT_DOES_NOT_REPLAY
    assert "observation 2 does not replay" in error.message


@pytest.mark.parametrize("query_type", [ComparisonQuery, DescriptivePreferenceQuery])
def test_a_pair_that_does_not_replay_is_named_by_its_pair_index(
    oracle: Oracle, segments: list[Segment], query_type: type
) -> None:
    pairs = ((segments[1], segments[2]), (segments[4], _perturbed(segments[1])))
    error = _error(oracle, query_type(f"bad-pair-index-{query_type.feedback_type.value}", TEST_ENV, pairs=pairs))
    assert re.search(r"\b(item|pair) 1\b", error.message), error.message


def test_a_start_that_does_not_restore_is_refused_by_its_item_index(oracle: Oracle, segments: list[Segment]) -> None:
    bad = SimState(Backend.MUJOCO, 3, physics=np.zeros(5))
    error = _error(oracle, DemonstrationQuery("bad-start", TEST_ENV, starts=(segments[1].start, bad), horizon=5))
    assert error.code is ErrorCode.SEGMENT_DOES_NOT_REPLAY
    assert re.search(r"\bitem 1\b", error.message) and "needs" in error.message


def _blas_threads() -> set[int]:
    return {lib["num_threads"] for lib in ThreadpoolController().info() if lib["user_api"] == "blas"}


def test_the_oracle_keeps_its_process_to_one_blas_thread_unless_told_not_to(tmp_path: Path) -> None:
    assert _blas_threads(), "numpy's BLAS is visible to threadpoolctl"
    with ThreadpoolController().limit(limits=2):  # afterwards, back to what the process had
        Oracle.create(with_world(oracle_config(tmp_path / "a", None), blas_threads=None), "blas-a").close()
        assert _blas_threads() == {2}, "None leaves the process alone"
        Oracle.create(oracle_config(tmp_path / "b", None), "blas-b").close()
        assert _blas_threads() == {1}


# --- without experts -----------------------------------------------------------------------------


def test_without_experts_only_demonstrations_and_corrections_are_refused(
    tmp_path: Path, segments: list[Segment]
) -> None:
    oracle = Oracle.create(oracle_config(tmp_path, expert_dir=None), "no-experts")
    try:
        assert oracle.world.calibration.sources == ("random",)
        assert oracle.world.calibration.gamma == oracle.config.world.default_gamma
        for query in one_query_per_type(TEST_ENV, [segments[1], segments[2]], "no-experts"):
            if query.feedback_type in (FeedbackType.DEMONSTRATION, FeedbackType.CORRECTION):
                error = _error(oracle, query)
                assert error.code is ErrorCode.NO_EXPERT_AVAILABLE
                assert query.feedback_type.value in error.message
            else:
                reply = _ask(oracle, query)
                assert reply.feedback_type is query.feedback_type  # type: ignore[attr-defined]
    finally:
        oracle.close()


# --- determinism and restarts --------------------------------------------------------------------


def _answers(oracle: Oracle, segments: list[Segment], prefix: str = "det") -> list[bytes]:
    queries = [
        *one_query_per_type(TEST_ENV, [segments[1], segments[2]], prefix),
        RatingQuery(f"{prefix}-many", TEST_ENV, segments=tuple(segments)),
        ComparisonQuery(f"{prefix}-pairs", TEST_ENV, pairs=tuple(zip(segments[:4], segments[4:], strict=True))),
    ]
    return [encode(_ask(oracle, q)) for q in queries]  # type: ignore[arg-type]


@pytest.mark.slow
def test_the_same_teacher_seed_gives_the_same_answers_and_another_seed_others(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[Segment]
) -> None:
    answers = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        teacher = TeacherConfig(beta=0.2, seed=seed, mistake_prob=0.1)
        oracle = Oracle.create(oracle_config(tmp_path / name, tiny_expert_dir, teacher=teacher), "oracle-det")
        try:
            answers.append(_answers(oracle, segments))
        finally:
            oracle.close()
    same, other = answers[1], answers[2]
    assert answers[0] == same
    assert answers[0] != other
    assert sum(a != b for a, b in zip(answers[0], other, strict=True)) >= 3


_RESUMED_KEYS = (
    "calibration_segments",
    "rating_window",
    "rating_online_returns",
    "rating_edges",
    "cluster_buffer",
    "cluster_version",
)


def _restart(config: OracleConfig, calibration_file: Path) -> Oracle:
    """Create an oracle on an existing state directory, checking that it did not rebuild anything."""
    mtime = calibration_file.stat().st_mtime_ns
    messages: list[str] = []
    oracle = Oracle.create(config, "oracle-restart", progress=messages.append)
    assert not any("collecting" in m or "rebuilding" in m for m in messages), messages
    assert any(f"from {calibration_file}" in m for m in messages), messages
    assert calibration_file.stat().st_mtime_ns == mtime
    return oracle


def test_a_restarted_oracle_reuses_its_state_and_answers_as_before(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[Segment]
) -> None:
    teacher = TeacherConfig(beta=0.1, seed=2)
    config = oracle_config(tmp_path / "running", tiny_expert_dir, teacher=teacher)
    running = Oracle.create(config, "oracle-restart")
    try:
        _ask(running, RatingQuery("restart-1", TEST_ENV, segments=tuple(segments)))
        running.save()
        # What a restart would find on disk now, copied with its modification times.
        shutil.copytree(tmp_path / "running", tmp_path / "copy", copy_function=shutil.copy2)
        saved = running.status()
        description = DescriptionQuery("restart-2", TEST_ENV, segments=(segments[1], segments[4]))
        rating = RatingQuery("restart-3", TEST_ENV, segments=tuple(segments))
        expected = [encode(_ask(running, description)), encode(_ask(running, rating))]
        final = running.status()
    finally:
        running.close()

    # Restarted in the same state directory: nothing rebuilt, everything resumed.
    again = _restart(config, tmp_path / "running" / TEST_ENV / "calibration.npz")
    try:
        resumed = again.status()
        assert {k: resumed[k] for k in _RESUMED_KEYS} == {k: final[k] for k in _RESUMED_KEYS}
    finally:
        again.close()

    # Restarted from the state saved mid-run: it answers exactly what the running oracle answered next.
    copy = with_world(config, state_dir=tmp_path / "copy")
    restarted = _restart(copy, tmp_path / "copy" / TEST_ENV / "calibration.npz")
    try:
        resumed = restarted.status()
        assert {k: resumed[k] for k in _RESUMED_KEYS} == {k: saved[k] for k in _RESUMED_KEYS}
        assert [encode(_ask(restarted, description)), encode(_ask(restarted, rating))] == expected
    finally:
        restarted.close()


def test_changed_settings_rebuild_the_calibration(tiny_expert_dir: Path, tmp_path: Path) -> None:
    Oracle.create(oracle_config(tmp_path, tiny_expert_dir), "oracle-rebuild").close()
    messages: list[str] = []
    config = oracle_config(tmp_path, tiny_expert_dir)
    changed = with_world(config, calibration_segments=10)
    rebuilt = Oracle.create(changed, "oracle-rebuild", progress=messages.append)
    try:
        assert any("rebuilding" in m for m in messages), messages
        assert len(rebuilt.world.calibration) == 10 * len(rebuilt.world.calibration.sources)
        assert rebuilt.status()["rating_online_returns"] == 0
    finally:
        rebuilt.close()


@pytest.mark.slow
def test_worker_processes_give_the_same_answers_as_inline(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[Segment]
) -> None:
    teacher = TeacherConfig(beta=0.1, seed=4)
    answers = []
    for n_workers in (0, 2):
        config = oracle_config(tmp_path / f"w{n_workers}", tiny_expert_dir, teacher=teacher, n_workers=n_workers)
        oracle = Oracle.create(config, "oracle-workers")
        try:
            assert oracle.status()["workers"] == n_workers
            queries = one_query_per_type(TEST_ENV, [segments[1], segments[2]], "workers")
            answers.append([encode(_ask(oracle, q)) for q in queries])
        finally:
            oracle.close()
    assert answers[0] == answers[1]


def test_noisy_demonstrations_differ_but_keep_their_start(
    tiny_expert_dir: Path, tmp_path: Path, segments: list[Segment]
) -> None:
    oracle = Oracle.create(oracle_config(tmp_path, tiny_expert_dir, teacher=TeacherConfig(beta=0.2)), "oracle-noisy")
    try:
        starts = tuple(s.start for s in segments[:3])
        reply = _ask(oracle, DemonstrationQuery("noisy-demo", TEST_ENV, starts=starts, horizon=20))
        assert isinstance(reply, DemonstrationReply)
        for start, demo in zip(starts, reply.demonstrations, strict=True):
            assert demo is not None and demo.start.elapsed_steps == start.elapsed_steps
            low, high = oracle.world.info.action_low, oracle.world.info.action_high
            assert low is not None and high is not None
            assert np.all(demo.actions >= low) and np.all(demo.actions <= high)
        sim = make_simulator(TEST_ENV)
        try:
            first = reply.demonstrations[0]
            assert first is not None
            with pytest.raises(ValueError, match="does not replay"):
                replay(sim, first, rtol=1e-5, atol=1e-5)  # the states carry the teacher's noise
        finally:
            sim.close()
    finally:
        oracle.close()


def test_every_feedback_type_has_a_handler() -> None:
    assert set(HANDLERS) == set(FeedbackType)
