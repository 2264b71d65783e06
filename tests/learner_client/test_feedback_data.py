"""Answered queries as training items (all six types), and the per-type datasets they go into."""

from __future__ import annotations

import numpy as np
import pytest

from learner_client.reward.labels import (
    LABELLERS,
    PREFERENCE_TARGET,
    LabelledItems,
    PairSet,
    TypeDataset,
    labelled_items,
    rating_target,
)
from learner_client.reward.model import FeatureEncoder
from learner_client.segments import random_rollout_from
from protocol import (
    Backend,
    ClusterDescription,
    ComparisonQuery,
    ComparisonReply,
    Correction,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DemonstrationReply,
    Description,
    DescriptionQuery,
    DescriptionReply,
    DescriptivePreference,
    DescriptivePreferenceQuery,
    DescriptivePreferenceReply,
    FeedbackType,
    Preference,
    Query,
    RatingQuery,
    RatingReply,
    Reply,
    Segment,
    SimState,
)
from simulation.segments import random_segments

ENV = "Hopper-v5"
OBS_DIM, ACT_DIM = 11, 3
STEPS = 10


@pytest.fixture(scope="module")
def segments() -> list[Segment]:
    """Real Hopper segments of random behaviour, each starting a few steps into its episode."""
    found = [s for s in random_segments(ENV, 12, STEPS, seed=3) if len(s) == STEPS and s.start.elapsed_steps > 0]
    assert len(found) >= 4
    return found


@pytest.fixture
def encoder() -> FeatureEncoder:
    return FeatureEncoder((OBS_DIM,), ACT_DIM, None)


def _features(encoder: FeatureEncoder, segment: Segment) -> np.ndarray:
    return encoder.raw(segment.observations, segment.actions)


def _description(
    assignments: list[int],
    ids: list[int],
    rewards: list[float],
    obs_shape: tuple[int, ...] = (OBS_DIM,),
    mean_actions: list[np.ndarray] | None = None,
) -> Description:
    """Cluster ``i``'s mean observation is all ``i``; its mean action ``0.1 i`` unless given."""
    actions = mean_actions if mean_actions is not None else [np.full(ACT_DIM, 0.1 * i) for i in ids]
    clusters = tuple(
        ClusterDescription(cid, np.full(obs_shape, float(cid)), action, reward, size=5 + cid)
        for cid, action, reward in zip(ids, actions, rewards, strict=True)
    )
    return Description.from_clusters(np.array(assignments, dtype=np.int64), clusters)


# --- ratings and comparisons -----------------------------------------------------------------


def test_rating_target_maps_one_to_ten_onto_minus_one_to_one() -> None:
    assert [rating_target(r) for r in (1, 10)] == [-1.0, 1.0]
    assert rating_target(5) < 0 < rating_target(6)
    assert rating_target(5) == pytest.approx(-rating_target(6))


def test_ratings_regress_the_mean_reward_and_skip_none(segments: list[Segment], encoder: FeatureEncoder) -> None:
    query = RatingQuery("q-r", ENV, tuple(segments[:3]))
    items = labelled_items(query, RatingReply("q-r", "a1", (10, None, 3)), encoder)
    assert items.unlabelled == 1 and not items.pairwise
    assert [target for _, target in items.regression] == [1.0, rating_target(3)]
    for (pairs, _), segment in zip(items.regression, (segments[0], segments[2]), strict=True):
        assert np.array_equal(pairs.features, _features(encoder, segment))
        assert np.allclose(pairs.weights, 1.0 / len(segment)), "a rating is of the mean reward"


def test_comparisons_become_preference_probabilities(segments: list[Segment], encoder: FeatureEncoder) -> None:
    a, b, c, d = segments[:4]
    query = ComparisonQuery("q-c", ENV, ((a, b), (c, d), (b, c), (d, a)))
    reply = ComparisonReply("q-c", "a1", (Preference.FIRST, Preference.EQUAL, None, Preference.SECOND))
    items = labelled_items(query, reply, encoder)
    assert items.unlabelled == 1 and not items.regression
    assert [p for _, _, p in items.pairwise] == [1.0, 0.5, 0.0], "equal is a tie, never a side"
    first, second, _ = items.pairwise[2]
    assert np.array_equal(first.features, _features(encoder, d))
    assert np.array_equal(second.features, _features(encoder, a))
    assert np.array_equal(first.weights, np.ones(STEPS)), "a segment's value is its return"
    assert PREFERENCE_TARGET == {Preference.FIRST: 1.0, Preference.SECOND: 0.0, Preference.EQUAL: 0.5}


# --- corrections and demonstrations ----------------------------------------------------------


def test_a_correction_is_preferred_over_its_segment_and_none_found_is_unlabelled(
    segments: list[Segment], encoder: FeatureEncoder
) -> None:
    a, b, c = segments[:3]
    better = random_rollout_from(ENV, seed=5)(a.start, len(a))  # a real segment from a's start state
    query = CorrectionQuery("q-x", ENV, (a, b, c))
    reply = CorrectionReply("q-x", "a1", (Correction(better), Correction(None), None))
    items = labelled_items(query, reply, encoder)
    assert items.unlabelled == 2, "'no better behaviour found' carries no label, like a skip"
    assert len(items.pairwise) == 1 and not items.regression
    first, second, p_first = items.pairwise[0]
    assert p_first == 1.0
    assert np.array_equal(first.features, _features(encoder, better))
    assert np.array_equal(second.features, _features(encoder, a))


def test_a_demonstration_is_preferred_over_random_behaviour_from_the_same_start(
    segments: list[Segment], encoder: FeatureEncoder
) -> None:
    a, b = segments[:2]
    demonstration = random_rollout_from(ENV, seed=11)(a.start, STEPS)  # stands in for an expert's rollout
    query = DemonstrationQuery("q-d", ENV, (a.start, b.start), horizon=STEPS)
    reply = DemonstrationReply("q-d", "a1", (demonstration, None))
    items = labelled_items(query, reply, encoder, random_rollout_from(ENV, seed=12))
    assert items.unlabelled == 1 and len(items.pairwise) == 1
    first, second, p_first = items.pairwise[0]
    assert p_first == 1.0
    assert np.array_equal(first.features, _features(encoder, demonstration))
    assert 0 < len(second.weights) <= len(demonstration), "as long as the demonstration unless its episode ends"
    # random behaviour from a's start state (a few steps into its episode, so no reset gives it):
    # its first observation is a's, and its actions are not the demonstration's
    assert a.start.elapsed_steps > 0
    assert np.array_equal(second.features[0, :OBS_DIM], a.observations[0].astype(np.float32))
    assert not np.allclose(second.features[:, OBS_DIM:], first.features[: len(second.weights), OBS_DIM:])


def test_a_demonstration_needs_a_random_rollout(segments: list[Segment], encoder: FeatureEncoder) -> None:
    query = DemonstrationQuery("q-d", ENV, (segments[0].start,), horizon=STEPS)
    with pytest.raises(ValueError, match="random_rollout"):
        labelled_items(query, DemonstrationReply("q-d", "a1", (segments[0],)), encoder)


# --- descriptions ----------------------------------------------------------------------------


def test_descriptions_regress_each_cluster_mean_onto_its_reward(
    segments: list[Segment], encoder: FeatureEncoder
) -> None:
    description = _description([0, 0, 0, 2, 2, 5], [0, 2, 5], [0.1, -0.2, 0.3])
    query = DescriptionQuery("q-s", ENV, tuple(segments[:2]))
    items = labelled_items(query, DescriptionReply("q-s", "a1", (description, None)), encoder)
    assert items.unlabelled == 1 and not items.pairwise
    assert [target for _, target in items.regression] == pytest.approx([0.1, -0.2, 0.3])
    for (pairs, _), row in zip(items.regression, range(3), strict=True):
        expected = encoder.raw(description.mean_observations[row], description.mean_actions[row])
        assert pairs.features.shape == (1, OBS_DIM + ACT_DIM) and np.array_equal(pairs.features[0], expected)
        assert np.array_equal(pairs.weights, [1.0])


def test_descriptive_preferences_weight_clusters_by_their_assignment_counts(
    segments: list[Segment], encoder: FeatureEncoder
) -> None:
    first = _description([0, 0, 0, 2, 2, 5], [0, 2, 5], [0.1, -0.2, 0.3])
    second = _description([7, 7, 7, 7], [4, 7], [1.0, 2.0])  # cluster 4 is described but no pair is in it
    query = DescriptivePreferenceQuery("q-p", ENV, ((segments[0], segments[1]), (segments[2], segments[3])))
    reply = DescriptivePreferenceReply("q-p", "a1", (DescriptivePreference(Preference.SECOND, first, second), None))
    items = labelled_items(query, reply, encoder)
    assert items.unlabelled == 1 and len(items.pairwise) == 1
    one, two, p_first = items.pairwise[0]
    assert p_first == 0.0
    assert np.allclose(one.weights, [3 / 6, 2 / 6, 1 / 6]) and np.allclose(two.weights, [0.0, 1.0])
    assert np.array_equal(one.features, encoder.raw(first.mean_observations, first.mean_actions))
    # with the judged cluster rewards as the model, a set's value is the region's reward
    assert float(one.weights @ first.rewards) == pytest.approx(first.reward)
    assert float(two.weights @ second.rewards) == pytest.approx(second.reward)


def test_a_preference_between_sampled_clusters_trains_on_those_two_clusters_alone(
    segments: list[Segment], encoder: FeatureEncoder
) -> None:
    first = _description([0, 0, 0, 2, 2, 5], [0, 2, 5], [0.1, -0.2, 0.3])
    second = _description([4, 7, 7, 7], [4, 7], [1.0, 2.0])
    query = DescriptivePreferenceQuery("q-c", ENV, ((segments[0], segments[1]), (segments[2], segments[3])))
    sampled = DescriptivePreference(Preference.FIRST, first, second, first_cluster=5, second_cluster=4)
    regions = DescriptivePreference(Preference.FIRST, first, second)
    items = labelled_items(query, DescriptivePreferenceReply("q-c", "a1", (sampled, regions)), encoder)
    (one, two, p_first), (region_one, region_two, _) = items.pairwise
    assert p_first == 1.0
    assert np.array_equal(one.features, encoder.raw(first.mean_observations[2:3], first.mean_actions[2:3]))
    assert np.array_equal(two.features, encoder.raw(second.mean_observations[0:1], second.mean_actions[0:1]))
    assert (one.features[0, 0], two.features[0, 0]) == (5.0, 4.0)  # cluster i's mean observation is all i
    assert np.array_equal(one.weights, [1.0]) and np.array_equal(two.weights, [1.0])
    # a region reply beside it keeps every cluster of its region
    assert region_one.features.shape == (3, OBS_DIM + ACT_DIM) and region_two.features.shape == (2, OBS_DIM + ACT_DIM)


def test_discrete_highway_descriptions_encode_mean_actions_as_mixed_one_hots() -> None:
    encoder = FeatureEncoder((5, 5), 1, 5)
    start = SimState(Backend.HIGHWAY, 0, reset_seed=3, action_history=np.zeros(0, dtype=np.int64))
    segment = Segment(np.zeros((4, 5, 5)), np.array([1, 1, 1, 2], dtype=np.int64), start)
    region = _description([0, 0, 0, 1], [0, 1], [0.5, 0.7], (5, 5), [np.array(1.25), np.array(3.0)])
    query = DescriptivePreferenceQuery("q-h", "highway-fast-v0", ((segment, segment),))
    reply = DescriptivePreferenceReply("q-h", "a1", (DescriptivePreference(Preference.EQUAL, region, region),))
    [(first, second, p_first)] = labelled_items(query, reply, encoder).pairwise
    assert p_first == 0.5 and first.features.shape == (2, 30)
    assert np.allclose(first.features[:, 25:], np.array([[0, 0.75, 0.25, 0, 0], [0, 0, 0, 1, 0]]))
    assert np.array_equal(first.features[1, :25], np.ones(25))
    assert np.array_equal(first.features, second.features)


# --- replies that do not answer their query --------------------------------------------------


def test_a_reply_of_another_type_is_an_error(segments: list[Segment], encoder: FeatureEncoder) -> None:
    query = RatingQuery("q-1", ENV, (segments[0],))
    with pytest.raises(ValueError, match="ComparisonReply does not answer a RatingQuery"):
        labelled_items(query, ComparisonReply("q-1", "a1", (Preference.FIRST,)), encoder)


def test_a_reply_to_another_query_is_an_error(segments: list[Segment], encoder: FeatureEncoder) -> None:
    query = RatingQuery("q-1", ENV, (segments[0],))
    with pytest.raises(ValueError, match="answers query 'q-2'"):
        labelled_items(query, RatingReply("q-2", "a1", (5,)), encoder)


def test_a_reply_with_another_item_count_is_an_error(segments: list[Segment], encoder: FeatureEncoder) -> None:
    a, b = segments[:2]
    description = _description([0], [0], [1.0])
    judged = DescriptivePreference(Preference.FIRST, description, description)
    rollout = random_rollout_from(ENV)
    mismatched: list[tuple[Query, Reply]] = [
        (RatingQuery("q", ENV, (a, b)), RatingReply("q", "a1", (5,))),
        (ComparisonQuery("q", ENV, ((a, b),)), ComparisonReply("q", "a1", (Preference.FIRST, None))),
        (CorrectionQuery("q", ENV, (a,)), CorrectionReply("q", "a1", ())),
        (DemonstrationQuery("q", ENV, (a.start,), horizon=STEPS), DemonstrationReply("q", "a1", (a, b))),
        (DescriptionQuery("q", ENV, (a, b)), DescriptionReply("q", "a1", (description,))),
        (DescriptivePreferenceQuery("q", ENV, ((a, b),)), DescriptivePreferenceReply("q", "a1", (judged, judged))),
    ]
    for query, reply in mismatched:
        with pytest.raises(ValueError, match="items for"):
            labelled_items(query, reply, encoder, rollout)


# --- TypeDataset -----------------------------------------------------------------------------


def _set(value: float, n: int, dim: int = 4) -> PairSet:
    return PairSet(np.full((n, dim), value, dtype=np.float32), np.full(n, 1.0 / n, dtype=np.float32))


def test_a_regression_dataset_grows_past_its_first_64_rows() -> None:
    dataset = TypeDataset(FeedbackType.RATING, max_pairs=5, dim=4)
    for i in range(150):
        added = dataset.add(LabelledItems(regression=[(_set(float(i), 1 + i % 5), i / 10)], unlabelled=i % 2))
        assert added == 1
    arrays = dataset.arrays()
    assert len(dataset) == 150 and dataset.unlabelled == 75
    assert arrays["x1"].shape == (150, 5, 4) and arrays["w1"].shape == (150, 5) and set(arrays) == {"x1", "w1", "y"}
    assert np.allclose(arrays["y"], np.arange(150) / 10)
    for i in (0, 63, 64, 127, 128, 149):  # rows on both sides of each growth
        n = 1 + i % 5
        assert np.array_equal(arrays["x1"][i, :n], np.full((n, 4), float(i)))
        assert np.allclose(arrays["w1"][i], [1.0 / n] * n + [0.0] * (5 - n)), "padding has weight 0"
        assert not arrays["x1"][i, n:].any()


def test_a_pairwise_dataset_keeps_first_second_and_target_aligned() -> None:
    dataset = TypeDataset(FeedbackType.COMPARISON, max_pairs=3, dim=4)
    early = dataset.arrays()
    for i in range(70):
        dataset.add(LabelledItems(pairwise=[(_set(i, 3), _set(-i, 2), i % 2 * 1.0)]))
    arrays = dataset.arrays()
    assert arrays["x1"].shape == arrays["x2"].shape == (70, 3, 4) and arrays["w2"].shape == (70, 3)
    assert np.array_equal(arrays["x1"][:, 0, 0], np.arange(70))
    assert np.array_equal(arrays["x2"][:, 0, 0], -np.arange(70))
    assert np.array_equal(arrays["y"], np.arange(70) % 2)
    assert np.allclose(arrays["w2"][:, 2], 0.0) and len(early["y"]) == 0, "an earlier view does not grow"


def test_a_dataset_rejects_items_of_the_other_shape() -> None:
    with pytest.raises(ValueError, match="takes pairwise items"):
        TypeDataset(FeedbackType.CORRECTION, 3, 4).add(LabelledItems(regression=[(_set(0, 1), 0.0)]))
    with pytest.raises(ValueError, match="takes regression items"):
        TypeDataset(FeedbackType.DESCRIPTION, 3, 4).add(LabelledItems(pairwise=[(_set(0, 1), _set(0, 1), 1.0)]))


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (_set(9.0, 2, dim=5), "features"),  # another feature length
        (_set(9.0, 4), "longer than the 3"),  # more pairs than stored
        (PairSet(np.zeros((2, 4), np.float32), np.ones(3, np.float32)), "weights"),
    ],
)
def test_a_set_that_does_not_fit_is_rejected_and_nothing_is_added(bad: PairSet, match: str) -> None:
    dataset = TypeDataset(FeedbackType.COMPARISON, max_pairs=3, dim=4)
    dataset.add(LabelledItems(pairwise=[(_set(1.0, 3), _set(2.0, 3), 1.0)]))
    for items in (
        LabelledItems(pairwise=[(_set(3.0, 3), _set(4.0, 3), 0.0), (_set(5.0, 3), bad, 0.0)], unlabelled=1),
        LabelledItems(pairwise=[(bad, _set(6.0, 3), 0.0)]),
    ):
        with pytest.raises(ValueError, match=match):
            dataset.add(items)
    assert len(dataset) == 1 and dataset.unlabelled == 0
    dataset.add(LabelledItems(pairwise=[(_set(7.0, 3), _set(8.0, 3), 0.5)]))
    arrays = dataset.arrays()
    # the rejected items left nothing behind: the new item's sets and target are in the same row
    assert np.array_equal(arrays["x1"][:, 0, 0], [1.0, 7.0]) and np.array_equal(arrays["x2"][:, 0, 0], [2.0, 8.0])
    assert np.array_equal(arrays["y"], [1.0, 0.5])
    regression = TypeDataset(FeedbackType.RATING, max_pairs=3, dim=4)
    with pytest.raises(ValueError, match=match):
        regression.add(LabelledItems(regression=[(_set(1.0, 2), 0.0), (bad, 1.0)]))
    assert len(regression) == 0 and regression.arrays()["x1"].shape == (0, 3, 4)


def test_labelled_items_fit_the_dataset_of_their_type(segments: list[Segment], encoder: FeatureEncoder) -> None:
    dataset = TypeDataset(FeedbackType.RATING, max_pairs=STEPS, dim=encoder.dim)
    query = RatingQuery("q-r", ENV, tuple(segments[:3]))
    assert dataset.add(labelled_items(query, RatingReply("q-r", "a1", (2, 9, None)), encoder)) == 2
    arrays = dataset.arrays()
    assert np.array_equal(arrays["x1"][1], _features(encoder, segments[1])) and dataset.unlabelled == 1
    assert np.allclose(arrays["w1"].sum(axis=1), 1.0)


def test_every_feedback_type_has_a_labeller() -> None:
    assert set(LABELLERS) == set(FeedbackType)
