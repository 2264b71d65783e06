"""What to ask next: the feedback type, the segments, and the query built from them.

The reward models here are set by hand (``linear_snapshot``): mask ``m`` of a type scores a pair as
exactly ``weights[m] @ [s, a]``, so every uncertainty and disagreement has a value known in advance.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from learner_client.feedback.selection import (
    GATE_FLOOR,
    PROGRESS_FLOOR,
    PROGRESS_MIN_ITEMS,
    PredictionCache,
    ProgressReference,
    SegmentChoice,
    TypeChoice,
    TypeChooser,
    UncertaintyProgress,
    build_query,
    select_items,
    type_uncertainties,
)
from learner_client.reward.joint import JointReward, RewardSnapshot
from learner_client.segments import RecordedSegment
from protocol import (
    ComparisonQuery,
    CorrectionQuery,
    DemonstrationQuery,
    DescriptionQuery,
    DescriptivePreferenceQuery,
    FeedbackType,
    RatingQuery,
    decode,
    encode,
)
from tests.support.rewards import (
    ACT_DIM,
    OBS_DIM,
    C,
    D,
    P,
    R,
    constant,
    exact_joint_reward,
    linear_snapshot,
    on_feature,
    recorded,
)


def test_the_hand_set_models_score_exactly_their_linear_rewards() -> None:
    rng = np.random.default_rng(0)
    weights = {R: rng.normal(size=(4, 5)), C: rng.normal(size=(4, 5))}
    snapshot = linear_snapshot(weights)
    observations, actions = rng.normal(size=(50, 3)), rng.normal(size=(50, 2))
    rewards = snapshot.predict(observations, actions)
    assert rewards.shape == (2, 4, 50)
    features = np.concatenate([observations, actions], axis=1)
    for t, w in enumerate(weights.values()):
        np.testing.assert_allclose(rewards[t], w @ features.T, rtol=1e-5, atol=1e-5)


# --- the feedback type ---------------------------------------------------------------------------


def test_round_robin_goes_through_the_types_in_order() -> None:
    chooser = TypeChooser((R, C, D), TypeChoice.ROUND_ROBIN)
    assert [chooser.choose() for _ in range(7)] == [R, C, D, R, C, D, R]


def test_random_covers_every_type_and_follows_its_seed() -> None:
    types = tuple(FeedbackType)
    chooser = TypeChooser(types, TypeChoice.RANDOM, seed=3)
    draws = [chooser.choose() for _ in range(300)]
    assert set(draws) == set(types)
    assert max(Counter(draws).values()) < 100  # about 50 each
    again = TypeChooser(types, TypeChoice.RANDOM, seed=3)
    assert [again.choose() for _ in range(300)] == draws
    other = TypeChooser(types, TypeChoice.RANDOM, seed=4)
    assert [other.choose() for _ in range(300)] != draws


def test_mix_follows_its_weights() -> None:
    chooser = TypeChooser((R, C, D), TypeChoice.MIX, mix={R: 3.0, C: 1.0}, seed=0)  # D is missing: weight 0
    counts = Counter(chooser.choose() for _ in range(4000))
    assert counts[D] == 0
    assert abs(counts[R] / 4000 - 0.75) < 0.03  # binomial sd 0.007
    assert abs(counts[C] / 4000 - 0.25) < 0.03


def test_mix_without_weights_is_uniform() -> None:
    chooser = TypeChooser((R, C), TypeChoice.MIX, seed=0)
    counts = Counter(chooser.choose() for _ in range(2000))
    assert abs(counts[R] / 2000 - 0.5) < 0.04


@pytest.mark.parametrize(
    "mix",
    [
        {R: -1.0, C: 2.0},
        {R: 0.0, C: 0.0},
        {R: float("nan"), C: 1.0},
        {R: float("inf"), C: 1.0},
        {R: 1.0, D: 1.0},  # D is not asked in this run
    ],
)
def test_mix_rejects_bad_weights(mix: dict[FeedbackType, float]) -> None:
    with pytest.raises(ValueError, match="mix"):
        TypeChooser((R, C), TypeChoice.MIX, mix=mix)


@pytest.mark.parametrize("cost", [0.0, -1.0, float("nan"), float("inf")])
def test_costs_must_be_positive_and_finite(cost: float) -> None:
    with pytest.raises(ValueError, match="costs"):
        TypeChooser((R, C), TypeChoice.UNCERTAINTY, costs={C: cost})


@pytest.mark.parametrize("types", [(), (R, C, R)])
def test_types_must_be_given_once_each(types: tuple[FeedbackType, ...]) -> None:
    with pytest.raises(ValueError):
        TypeChooser(types, TypeChoice.ROUND_ROBIN)


def test_uncertainty_asks_untrained_types_first_then_the_most_uncertain_per_cost() -> None:
    chooser = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY)
    with pytest.raises(ValueError, match="uncertainties"):
        chooser.choose(None)
    # C is trained, R has no model yet (inf) and D none either (missing): they go first, in turn.
    untrained_first = [chooser.choose({R: float("inf"), C: 5.0}) for _ in range(4)]
    assert set(untrained_first) == {R, D} and untrained_first[0] != untrained_first[1]
    assert chooser.choose({R: 1.0, C: 3.0, D: 2.0}) is C
    assert chooser.choose({R: 1.0, C: 3.0, D: 2.0}) is C  # argmax, not in turn
    costly = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY, costs={C: 4.0, D: 1.5})
    assert costly.choose({R: 1.0, C: 3.0, D: 2.0}) is D  # scores 1, 0.75, 1.33


def test_uncertainty_is_weighed_by_each_types_validation_gate_with_a_floor() -> None:
    chooser = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY)
    uncertain = {R: 1.0, C: 3.0, D: 2.0}
    assert chooser.choose(uncertain, gates={R: 0.5, C: 0.1, D: 0.6}) is D  # scores 0.5, 0.3, 1.2
    # a type that does not validate (gate 0) still counts at GATE_FLOOR: asked once the others are known
    assert chooser.choose({R: 1.0, C: 100.0, D: 0.5}, gates={R: 0.0, C: 0.0, D: 0.02}) is C
    assert chooser.choose({R: 1.0, C: 0.1, D: 0.5}, gates={R: 0.0, C: 0.0, D: 0.9}) is D


def test_a_share_floor_asks_the_starved_type_until_it_has_its_share() -> None:
    """H9: a type the scores never pick (low gate, low uncertainty) still gets ``floor`` of the items."""
    chooser = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY, floor=0.1)
    uncertain, gates = {R: 1.0, C: 3.0, D: 0.1}, {R: 0.5, C: 0.5, D: 0.05}
    assert chooser.choose(uncertain, gates=gates, asked={R: 40, C: 50, D: 9}) is D  # 9 of 99 < 10 %
    assert chooser.last is not None and chooser.last.reason == "below its floor"
    assert chooser.choose(uncertain, gates=gates, asked={R: 40, C: 50, D: 10}) is C  # 10 of 100: the scores again
    # the furthest below goes first; a type not served does not count
    assert chooser.choose(uncertain, gates=gates, asked={R: 2, C: 90, D: 5}) is R
    assert chooser.choose(uncertain, {C, D}, gates, asked={R: 0, C: 90, D: 5}) is D
    # untrained types still go first, and without a floor nothing changes
    assert chooser.choose({R: float("inf"), C: 3.0, D: 0.1}, gates=gates, asked={R: 0, C: 90, D: 0}) is R
    assert TypeChooser((R, C, D), TypeChoice.UNCERTAINTY).choose(uncertain, gates=gates, asked={C: 90}) is C


def test_yields_score_each_type_per_asked_item() -> None:
    """H9: a type whose one answered item trains many (descriptions: one per cluster) is worth that
    many times its uncertainty; a type without a measured yield counts 1."""
    chooser = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY)
    uncertain, gates = {R: 1.0, C: 3.0, D: 0.5}, {R: 0.5, C: 0.5, D: 0.2}
    assert chooser.choose(uncertain, gates=gates) is C  # scores 0.5, 1.5, 0.1
    assert chooser.choose(uncertain, gates=gates, yields={D: 20.0}) is D  # 0.5, 1.5, 2.0
    assert chooser.last is not None and chooser.last.weights[D] == pytest.approx(0.2 * 20.0)
    assert chooser.last.scores == pytest.approx({R: 0.5, C: 1.5, D: 2.0})
    # a type whose answers labelled nothing is not asked on its score
    assert chooser.choose(uncertain, gates=gates, yields={C: 0.0}) is R


def _spread(spread: float, centre: float = 1.0, n_masks: int = 4) -> np.ndarray:
    """Mask coefficients on feature 0 whose std is ``spread``: on constant-1 segments, an uncertainty
    of exactly ``spread`` (``exact_joint_reward``'s running std is 1)."""
    signs = np.tile([1.0, -1.0], n_masks // 2)
    return on_feature(centre + spread * signs)


def _joint(version: int, **spreads: float) -> JointReward:
    types = {"C": C, "D": D}
    return exact_joint_reward(linear_snapshot({types[k]: _spread(v) for k, v in spreads.items()}, version=version))


def test_progress_is_the_share_of_the_expected_fall_measured_on_the_references_segments() -> None:
    """From 16 to 64 items an ensemble's spread should halve (1 / sqrt(items)): halved is full progress,
    flat the floor, a quarter lower half of it; measured on the segments of the reference, not on the
    agent's latest (on which it may rise however much the type has learned)."""
    then, later = constant([1.0] * 8), constant([5.0] * 8)  # the agent has moved on: 5x the uncertainty there
    assert type_uncertainties(_joint(1, C=0.4), then, (C,))[C] == pytest.approx(0.4)
    for now, factor in [(0.2, 1.0), (0.1, 1.0), (0.3, 0.5), (0.4, PROGRESS_FLOOR), (0.6, PROGRESS_FLOOR)]:
        progress = UncertaintyProgress()
        assert progress.factors(_joint(1, C=0.4), then, {C: 0.4}, {C: 16}) == {C: 1.0}  # no reference yet
        assert len(progress.references[C]) == 1
        assert progress.factors(_joint(2, C=now), later, {C: 5 * now}, {C: 64})[C] == pytest.approx(factor)
        assert [r.asked for r in progress.references[C]] == [16, 64]  # its items doubled: a new reference
    progress = UncertaintyProgress()
    for n in (8, 16, 32, 64, 128):
        progress.factors(_joint(n, C=0.4), then, {C: 0.4}, {C: n})
    assert [r.asked for r in progress.references[C]] == [32, 64, 128]  # measured from 32: 8 and 16 are let go
    assert {asked for _, asked in progress._measured} == {32}  # and so is what was measured on them


def test_progress_waits_for_items_since_a_reference_and_for_a_model() -> None:
    progress = UncertaintyProgress()
    segments = constant([1.0] * 8)
    progress.factors(_joint(1, C=0.4), segments, {C: 0.4, D: float("inf")}, {C: 300, D: 8})
    assert D not in progress.references or not progress.references[D]  # no model: nothing to fall from
    flat = _joint(2, C=0.4)
    # a resumed run's first reference is at 300 items: measured from once it has four times as many (an
    # expected fall of half), which also keeps one model's noise from deciding the factor
    assert progress.factors(flat, segments, {C: 0.4}, {C: 1199})[C] == 1.0
    assert progress.factors(flat, segments, {C: 0.4}, {C: 1200})[C] == PROGRESS_FLOOR
    on_course = _joint(3, C=0.2)  # halved: fallen as 1 / sqrt(items) since
    assert progress.factors(on_course, segments, {C: 0.4}, {C: 1200})[C] == pytest.approx(1.0)
    young = UncertaintyProgress()
    young.factors(flat, segments, {C: 0.4}, {C: 4})
    assert young.factors(flat, segments, {C: 0.4}, {C: 4 + PROGRESS_MIN_ITEMS - 1})[C] == 1.0  # 4x, but 31 items
    assert young.factors(flat, segments, {C: 0.4}, {C: 4 + PROGRESS_MIN_ITEMS})[C] == PROGRESS_FLOOR
    # a type never asked has no reference and counts fully
    assert progress.factors(flat, segments, {C: 0.4}, {C: 0})[C] == 1.0


def test_a_references_uncertainty_is_the_choosers_on_the_same_segments() -> None:
    """``ProgressReference`` keeps arrays, not segments (it is saved with the run): its measure must be
    ``type_uncertainties``' own, on any model."""
    rng = np.random.default_rng(0)
    joint = exact_joint_reward(linear_snapshot({C: rng.normal(size=(4, 5)), D: rng.normal(size=(4, 5))}))
    segments = [recorded(rng.normal(size=(n, OBS_DIM)), rng.normal(size=(n, ACT_DIM))) for n in (5, 9, 3)]
    expected = type_uncertainties(joint, segments, (C, D))
    for t in (C, D):
        reference = ProgressReference.of(t, 8, expected[t], segments)
        assert reference.uncertainty_now(joint) == pytest.approx(expected[t], rel=1e-5)  # float32 steps
    assert ProgressReference.of(R, 8, 1.0, segments).uncertainty_now(joint) == float("inf")  # no such model


def test_references_are_kept_in_the_run_so_that_a_resumed_run_measures_from_them(tmp_path: Path) -> None:
    directory = tmp_path / "progress_references"
    segments = constant([1.0] * 8)
    progress = UncertaintyProgress(directory)
    for n in (8, 16, 32):
        progress.factors(_joint(n, C=0.4), segments, {C: 0.4}, {C: n})
    assert sorted(p.name for p in directory.iterdir()) == ["comparison_16.npz", "comparison_32.npz", "comparison_8.npz"]
    (directory / "comparison_64.npz.partial.npz").write_bytes(b"cut short")  # a crash mid-write
    (directory / "rating_8.npz").write_bytes(b"not an npz")  # a damaged file: set aside, not a crash
    resumed = UncertaintyProgress(directory)
    assert R not in resumed.references and not (directory / "rating_8.npz").exists()
    assert len(list(directory.glob("rating_8.npz.quarantined-*"))) == 1
    assert [r.asked for r in resumed.references[C]] == [8, 16, 32]
    # measured from its 8th item's reference as the first run would have been (flat: the floor) ...
    assert resumed.factors(_joint(40, C=0.4), segments, {C: 0.4}, {C: 40})[C] == PROGRESS_FLOOR
    assert resumed.factors(_joint(41, C=0.2), segments, {C: 0.2}, {C: 128})[C] == pytest.approx(1.0)
    # ... and the references no longer needed are gone from the run too
    assert [r.asked for r in resumed.references[C]] == [32, 128]
    kept = sorted(p.name for p in directory.glob("comparison_*[0-9].npz"))
    assert kept == ["comparison_128.npz", "comparison_32.npz"]


def test_with_progress_a_type_whose_uncertainty_never_falls_stops_taking_the_budget() -> None:
    """H9h: corrections' disagreement on the agent's segments stayed at ~0.70 however many were asked, and
    they took 1,251 of 1,451 items. Here C's stays at 1.0 and D's falls as 1 / sqrt(items) from 0.6."""

    def run(with_progress: bool, queries: int = 30) -> dict[FeedbackType, int]:
        chooser, progress = TypeChooser((C, D), TypeChoice.UNCERTAINTY), UncertaintyProgress()
        asked, segments = {C: 8, D: 8}, constant([1.0] * 8)
        for version in range(queries):
            joint = _joint(version, C=1.0, D=0.6 * np.sqrt(8 / asked[D]))
            uncertain = type_uncertainties(joint, segments, (C, D))
            factors = progress.factors(joint, segments, uncertain, asked) if with_progress else None
            chosen = chooser.choose(uncertain, gates={C: 1.0, D: 1.0}, asked=asked, progress=factors)
            assert chosen is not None
            asked[chosen] += 8
        return {t: n - 8 for t, n in asked.items()}

    assert run(with_progress=False) == {C: 240, D: 0}
    # C is measured once it has 32 items past its first reference, then floored; D keeps full weight
    assert run(with_progress=True) == {C: 32, D: 208}


def test_the_progress_factor_multiplies_the_score_and_is_in_the_log() -> None:
    chooser = TypeChooser((C, D), TypeChoice.UNCERTAINTY)
    assert chooser.choose({C: 1.0, D: 0.5}, progress={C: 0.1}) is D  # 0.1 against 0.5
    assert chooser.last is not None and chooser.last.weights == pytest.approx({C: 0.1, D: 1.0})
    assert chooser.last.progress == {C: 0.1}  # what was measured, for the run's choices.csv
    assert chooser.choose({C: 1.0, D: 0.5}, progress={C: 0.6}) is C


@pytest.mark.parametrize("floor", [-0.1, 0.34, float("nan")])
def test_a_share_floor_the_types_cannot_all_have_is_refused(floor: float) -> None:
    with pytest.raises(ValueError, match="share floor"):
        TypeChooser((R, C, D), TypeChoice.UNCERTAINTY, floor=floor)


def test_each_choice_is_kept_with_what_it_weighed() -> None:
    """``last``: the run's log shows the type chosen beside every type's uncertainty, weight and score."""
    chooser = TypeChooser((R, C, D), TypeChoice.UNCERTAINTY, costs={D: 2.0})
    assert chooser.last is None
    assert chooser.choose({R: 1.0, C: 3.0, D: 4.0}, gates={R: 0.5, C: 0.1, D: 0.0}) is R
    decision = chooser.last
    assert decision is not None and decision.chosen is R and decision.reason == "highest score"
    assert decision.uncertainties == {R: 1.0, C: 3.0, D: 4.0}
    assert decision.weights == pytest.approx({R: 0.5, C: 0.1, D: GATE_FLOOR / 2.0})  # gate (floored) / cost
    assert decision.scores == pytest.approx({R: 0.5, C: 0.3, D: 4.0 * GATE_FLOOR / 2.0})
    chooser.choose({R: float("inf"), C: 3.0}, available={R, C})
    assert chooser.last is not None and chooser.last.chosen is R and chooser.last.reason == "untrained first"
    assert set(chooser.last.uncertainties) == {R, C} and not chooser.last.scores  # D is not served: not weighed
    assert chooser.choose({R: 1.0}, available=set()) is None and chooser.last is None

    mix = TypeChooser((R, C), TypeChoice.MIX, mix={R: 3.0, C: 1.0})
    mix.choose()
    assert mix.last is not None and mix.last.reason == "drawn" and mix.last.weights == pytest.approx({R: 0.75, C: 0.25})
    turns = TypeChooser((R, C), TypeChoice.ROUND_ROBIN)
    turns.choose({R: 2.0, C: 1.0})
    assert turns.last is not None and turns.last.reason == "in turn" and turns.last.uncertainties == {R: 2.0, C: 1.0}
    assert not turns.last.weights


# --- uncertainty of a type -----------------------------------------------------------------------


def test_type_uncertainties_are_inf_without_a_model() -> None:
    assert type_uncertainties(JointReward(), constant([1.0, 2.0]), (R, C)) == {R: float("inf"), C: float("inf")}
    snapshot = linear_snapshot({R: on_feature([1, 2, 0, 1])})
    joint_reward = exact_joint_reward(snapshot)
    uncertainties = type_uncertainties(joint_reward, constant([1.0, 2.0]), (R, C))
    assert np.isfinite(uncertainties[R]) and uncertainties[C] == float("inf")  # C has no model yet
    assert type_uncertainties(joint_reward, [], (R,)) == {R: float("inf")}


def test_type_uncertainty_is_the_mean_spread_over_masks_in_units_of_the_type_std() -> None:
    coefficients = np.array([1.0, 2.0, 0.0, 1.0])
    snapshot = linear_snapshot({R: on_feature(coefficients)})
    joint_reward = JointReward()
    joint_reward.publish_with_stats(snapshot, mean=np.array([0.3]), var=np.array([4.0]), count=100.0)
    rng = np.random.default_rng(1)
    candidates = [recorded(rng.normal(size=(length, OBS_DIM))) for length in (5, 8, 3)]
    # per step, the spread over masks of c_m * x0 is std(c) |x0|; mean over steps, then over segments
    per_segment = [coefficients.std() * np.abs(s.segment.observations[:, 0]).mean() for s in candidates]
    expected = np.mean(per_segment) / np.sqrt(4.0 + 1e-8)
    assert type_uncertainties(joint_reward, candidates, (R,))[R] == pytest.approx(expected, rel=1e-5)


def test_type_uncertainty_is_comparable_across_output_scales() -> None:
    """A type whose masks disagree more, relative to what it predicts, is the more uncertain, even when
    another type's raw outputs (and so its raw spread) are a thousand times larger."""
    confident_but_large = 1000.0 * np.array([1.0, 1.1, 0.9, 1.0])  # relative spread 0.07
    unsure_but_small = np.array([1.0, 2.0, 0.0, 1.0])  # relative spread 0.7
    snapshot = linear_snapshot({R: on_feature(confident_but_large), C: on_feature(unsure_but_small)})
    rng = np.random.default_rng(2)
    reference = rng.normal(size=(500, OBS_DIM))
    joint_reward = JointReward()
    joint_reward.publish(snapshot, reference, np.zeros((500, ACT_DIM)))  # each type's own running std
    candidates = [recorded(rng.normal(size=(10, OBS_DIM))) for _ in range(20)]

    raw_spread = PredictionCache().get(joint_reward, candidates)
    assert raw_spread is not None and raw_spread[1][0].mean() > 50 * raw_spread[1][1].mean()
    uncertainties = type_uncertainties(joint_reward, candidates, (R, C))
    assert uncertainties[C] > uncertainties[R]
    relative_spread = [c.std() / c.mean() for c in (unsure_but_small, confident_but_large)]
    ratio = relative_spread[0] / relative_spread[1]
    assert uncertainties[C] / uncertainties[R] == pytest.approx(ratio, rel=1e-2)


# --- the segments --------------------------------------------------------------------------------


@pytest.mark.parametrize("strategy", [SegmentChoice.DISAGREEMENT, "disagreement"])
def test_disagreement_picks_the_segments_whose_predicted_returns_disagree_most(strategy: SegmentChoice) -> None:
    values = [0.3, -2.0, 0.1, 1.5, -0.2, 0.9, 0.0, 2.5, -0.7, 0.4, 1.1, -1.2]
    candidates = constant(values)
    joint_reward = exact_joint_reward(linear_snapshot({R: on_feature([1, 2, 0, 1]), C: on_feature([9, 9, 9, 9])}))
    # Under R (not C, whose masks agree everywhere) the predicted returns spread as std(c) * |5 x0|:
    # the largest |x0| disagree most.
    items = select_items(R, candidates, 3, strategy, joint_reward, np.random.default_rng(0), oversample=10)
    assert [item[0].segment.observations[0, 0] for item in items] == [2.5, -2.0, 1.5]


@pytest.mark.parametrize("feedback_type", [C, P])
def test_disagreement_over_pairs_picks_the_pair_whose_preference_is_uncertain(feedback_type: FeedbackType) -> None:
    candidates = constant([0.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0])  # one segment the masks judge differently
    loud = candidates[3]
    joint_reward = exact_joint_reward(linear_snapshot({feedback_type: on_feature([1, 2, 0, 1])}))
    for seed in range(10):  # four random pairs each time: random choice would miss the loud one 3 times in 4
        rng = np.random.default_rng(seed)
        (pair,) = select_items(feedback_type, candidates, 1, SegmentChoice.DISAGREEMENT, joint_reward, rng)
        assert any(s is loud for s in pair)
    random_picks = [
        select_items(feedback_type, candidates, 1, SegmentChoice.RANDOM, joint_reward, np.random.default_rng(s))[0]
        for s in range(10)
    ]
    assert any(all(s is not loud for s in pair) for pair in random_picks)


def test_pair_disagreement_takes_returns_far_apart_in_its_stride() -> None:
    """Preference probabilities of returns thousands apart saturate; they must not overflow (and warn)."""
    candidates = constant([0.0, 400.0, -400.0, 0.0, 900.0, -900.0])
    joint_reward = exact_joint_reward(linear_snapshot({C: on_feature([1, 2, 0, 1])}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        items = select_items(C, candidates, 2, SegmentChoice.DISAGREEMENT, joint_reward, np.random.default_rng(0))
    assert len(items) == 2


def test_disagreement_falls_back_to_random_without_the_types_model() -> None:
    candidates = constant([float(v) for v in range(12)])
    trained_other = exact_joint_reward(linear_snapshot({C: on_feature([1, 2, 0, 1])}))
    for joint_reward in (JointReward(), trained_other):  # no model at all; none for ratings
        picks = [
            select_items(R, candidates, 3, SegmentChoice.DISAGREEMENT, joint_reward, np.random.default_rng(seed))
            for seed in range(20)
        ]
        assert all(len(items) == 3 and len({id(s) for (s,) in items}) == 3 for items in picks)
        assert len({id(s) for items in picks for (s,) in items}) == 12  # all of them come up, not a fixed top 3


@pytest.mark.parametrize("feedback_type", list(FeedbackType))
@pytest.mark.parametrize("strategy", list(SegmentChoice))
def test_pair_types_get_pairs_and_the_others_single_segments(
    feedback_type: FeedbackType, strategy: SegmentChoice
) -> None:
    candidates = constant([float(v) for v in range(30)])
    joint_reward = exact_joint_reward(linear_snapshot({t: on_feature([1, 2, 0, 1]) for t in FeedbackType}))
    items = select_items(feedback_type, candidates, 4, strategy, joint_reward, np.random.default_rng(0))
    assert len(items) == 4
    per_item = 2 if feedback_type in (C, P) else 1
    assert all(len(item) == per_item for item in items)
    chosen = [id(s) for item in items for s in item]
    assert len(set(chosen)) == len(chosen)  # no segment twice, not even within a pair
    assert set(chosen) <= {id(s) for s in candidates}


def test_a_short_pool_gives_fewer_items() -> None:
    joint_reward = JointReward()
    rng = np.random.default_rng(0)
    assert select_items(C, constant([1.0]), 2, SegmentChoice.RANDOM, joint_reward, rng) == []
    assert select_items(R, [], 2, SegmentChoice.DISAGREEMENT, joint_reward, rng) == []
    assert len(select_items(C, constant([1.0, 2, 3, 4, 5]), 4, SegmentChoice.DISAGREEMENT, joint_reward, rng)) == 2
    assert len(select_items(R, constant([1.0, 2]), 4, SegmentChoice.RANDOM, joint_reward, rng)) == 2


# --- the query -----------------------------------------------------------------------------------


@pytest.mark.parametrize("feedback_type", [*FeedbackType, "rating"])
def test_build_query_gives_a_valid_query_of_each_type(feedback_type: FeedbackType) -> None:
    segments = constant([0.5, -0.5, 1.0, 2.0], length=10)
    pairs = feedback_type in (C, P)
    items: list[tuple[RecordedSegment, ...]] = (
        [(segments[0], segments[1]), (segments[2], segments[3])] if pairs else [(s,) for s in segments]
    )
    query = build_query("q-1", "Hopper-v5", feedback_type, items)
    assert query.feedback_type is FeedbackType(feedback_type)
    assert query.query_id == "q-1" and query.env_id == "Hopper-v5"
    assert encode(decode(encode(query))) == encode(query)  # valid on the wire too
    if isinstance(query, ComparisonQuery | DescriptivePreferenceQuery):
        assert [(a, b) for a, b in query.pairs] == [(x.segment, y.segment) for x, y in items]
    elif isinstance(query, DemonstrationQuery):
        assert query.starts == tuple(s.segment.start for (s,) in items)
        assert query.horizon == 10  # the segment length: a demonstration is compared with segments
    else:
        assert isinstance(query, RatingQuery | CorrectionQuery | DescriptionQuery)
        assert query.segments == tuple(s.segment for (s,) in items)


def test_a_demonstration_is_as_long_as_the_longest_segment() -> None:
    short, full = recorded(np.zeros((7, OBS_DIM))), recorded(np.ones((50, OBS_DIM)))
    query = build_query("q", "Hopper-v5", D, [(short,), (full,)])
    assert isinstance(query, DemonstrationQuery) and query.horizon == 50


# --- the prediction cache ------------------------------------------------------------------------


def test_prediction_cache_returns_each_segments_returns_and_spread() -> None:
    rng = np.random.default_rng(5)
    snapshot = linear_snapshot({R: rng.normal(size=(4, 5)), C: rng.normal(size=(4, 5))})
    joint_reward = exact_joint_reward(snapshot)
    segments = [recorded(rng.normal(size=(n, OBS_DIM)), rng.normal(size=(n, ACT_DIM))) for n in (4, 9, 1)]
    cache = PredictionCache()
    assert cache.get(JointReward(), segments) is None and cache.get(joint_reward, []) is None
    result = cache.get(joint_reward, segments)
    assert result is not None
    returns, spread = result
    assert returns.shape == (2, 4, 3) and spread.shape == (2, 3)
    for i, s in enumerate(segments):
        rewards = snapshot.predict(s.segment.observations, s.segment.actions)  # (T, M, steps)
        np.testing.assert_allclose(returns[:, :, i], rewards.sum(axis=2), rtol=1e-5)
        np.testing.assert_allclose(spread[:, i], rewards.std(axis=1).mean(axis=1), rtol=1e-5)


def test_prediction_cache_scores_once_per_model_version() -> None:
    rng = np.random.default_rng(6)
    snapshot = linear_snapshot({R: on_feature([1, 2, 0, 1])})
    joint_reward = exact_joint_reward(snapshot)
    first, second = recorded(rng.normal(size=(5, OBS_DIM))), recorded(rng.normal(size=(6, OBS_DIM)))
    cache = PredictionCache()
    before = cache.get(joint_reward, [first])
    assert before is not None
    tripled = linear_snapshot({R: on_feature([3, 6, 0, 3])})  # the same version, another net
    joint_reward.publish_with_stats(tripled, np.zeros(1), np.ones(1), 1e15)
    cached = cache.get(joint_reward, [second, first])
    assert cached is not None
    np.testing.assert_array_equal(cached[0][..., 1], before[0][..., 0])  # ``first`` is not scored again
    scored_now = tripled.predict(second.segment.observations, second.segment.actions).sum(axis=2)
    np.testing.assert_allclose(cached[0][..., 0], scored_now, rtol=1e-5)  # a new segment is scored by today's net

    joint_reward.publish_with_stats(
        RewardSnapshot(2, tripled.net, tripled.encoder, tripled.trained), np.zeros(1), np.ones(1), 1.0
    )
    fresh = cache.get(joint_reward, [first])
    assert fresh is not None
    np.testing.assert_allclose(fresh[0][..., 0], 3.0 * before[0][..., 0], rtol=1e-5)  # a new version: scored anew


class PublishesMidway(PredictionCache):
    """A real cache, during whose scoring (``when``: before or after) the agent's thread publishes
    another model, as it may at any time: the planner scores in a thread of its own."""

    def __init__(self, then: RewardSnapshot, when: str) -> None:
        super().__init__()
        self.then: RewardSnapshot | None = then
        self.when = when

    def get(
        self, joint_reward: JointReward, segments: Sequence[RecordedSegment]
    ) -> tuple[np.ndarray, np.ndarray] | None:
        if self.when == "before":
            self._publish(joint_reward)
        result = super().get(joint_reward, segments)
        self._publish(joint_reward)
        return result

    def _publish(self, joint_reward: JointReward) -> None:
        if self.then is not None:
            n = len(self.then.trained)
            joint_reward.publish_with_stats(self.then, np.zeros(n), np.ones(n), count=1e15)
            self.then = None


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_model_published_during_scoring_is_not_mixed_with_the_one_before(when: str) -> None:
    """The old model knew R; the new one knows C (masks agreeing) then R: rows of one must not be read
    as the types of the other."""
    old = linear_snapshot({R: on_feature([1, 2, 0, 1])}, version=1)
    new = linear_snapshot({C: on_feature([1, 1, 1, 1]), R: on_feature([1, 3, 0, 1])}, version=2)
    values = [0.5, -1.0, 0.3, 2.0, 0.1, -0.4]
    candidates = constant(values)
    cache = PublishesMidway(new, when)
    uncertainties = type_uncertainties(exact_joint_reward(old), candidates, (R, C), cache)
    assert uncertainties[C] == pytest.approx(0.0, abs=1e-6)  # the new model's C, not the old model's R
    assert uncertainties[R] == pytest.approx(np.std([1, 3, 0, 1]) * np.mean(np.abs(values)), rel=1e-4)

    for seed in range(5):  # under C's row every score is 0: the pick would be the pool's first, at random
        cache = PublishesMidway(new, when)
        rng = np.random.default_rng(seed)
        (item,) = select_items(R, candidates, 1, SegmentChoice.DISAGREEMENT, exact_joint_reward(old), rng, cache=cache)
        assert item[0].segment.observations[0, 0] == 2.0
