"""The joint reward: per-type running standardisation, publication, and the two combinations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from learner_client.config import LearnerConfig
from learner_client.reward.joint import (
    REWARD_SHIFT,
    VARIANCE_FLOOR,
    Combination,
    JointReward,
    RewardSnapshot,
    combine,
    mean_over,
)
from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
from protocol import FeedbackType

OBS_DIM, ACT_DIM = 5, 2
TYPES = (FeedbackType.RATING, FeedbackType.COMPARISON)


def _snapshot(version: int = 1, types: tuple[FeedbackType, ...] = TYPES) -> RewardSnapshot:
    """Types on very different scales: type i's output is multiplied by 10^i and shifted by 5i."""
    encoder = FeatureEncoder((OBS_DIM,), ACT_DIM, None)
    models = []
    for i in range(len(types)):
        model = MaskedMLP(encoder.dim, RewardNetConfig(hidden=(16, 16), seed=i))
        last: torch.nn.Linear = model.layers[-1]  # type: ignore[assignment]
        with torch.no_grad():
            last.weight.mul_(10.0**i)
            last.bias.add_(5.0 * i)
        models.append(model)
    return RewardSnapshot(version, TypedRewardNet(models).eval(), encoder, types)


def _pairs(n: int, seed: int, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(shift, 1.0, size=(n, OBS_DIM)), rng.uniform(-1, 1, size=(n, ACT_DIM)).astype(np.float32)


def _stats_of(joint: JointReward) -> tuple[np.ndarray, np.ndarray, float]:
    stats = joint.stats()
    assert stats is not None
    return stats.mean.copy(), stats.var.copy(), float(stats.count)


# --- before any model ------------------------------------------------------------------------


def test_zeros_before_any_model() -> None:
    joint = JointReward(Combination.INVERSE_VARIANCE)
    obs, act = _pairs(6, 0)
    reward = joint(obs, act)
    assert reward.shape == (6,) and reward.dtype == np.float32 and not reward.any()
    z, variance = joint.standardised(obs, act)
    assert z.shape == variance.shape == (0, 6)
    assert joint.version == 0 and joint.snapshot is None and joint.stats() is None and joint.scale() is None


# --- standardisation -------------------------------------------------------------------------


def test_publish_starts_each_types_statistics_from_its_reference_predictions() -> None:
    joint = JointReward()
    snapshot = _snapshot(version=3)
    reference = _pairs(500, 1)
    joint.publish(snapshot, *reference)
    assert joint.version == 3 and joint.snapshot is snapshot
    per_type = snapshot.predict(*reference).mean(axis=1)  # (T, B): the mean over masks
    mean, var, count = _stats_of(joint)
    assert np.allclose(mean, per_type.mean(axis=1), rtol=1e-5, atol=1e-6)
    assert np.allclose(var, per_type.var(axis=1), rtol=1e-3, atol=1e-6)  # SB3 starts at count 1e-4 of N(0, 1)
    assert count == pytest.approx(500, abs=1e-3)
    assert var[1] > 50 * var[0], "the second type is on a much larger scale (the test's premise)"
    scale = joint.scale()
    assert scale is not None and np.allclose(scale, np.sqrt(var + 1e-8))
    # on the reference itself, every type is standardised to mean 0 and std 1, whatever its scale
    z, variance = joint.standardised(*reference, update=False)
    assert z.shape == variance.shape == (2, 500)
    assert np.allclose(z.mean(axis=1), 0.0, atol=1e-4) and np.allclose(z.std(axis=1), 1.0, atol=1e-3)
    # the variance over masks is in the same standardised units
    raw = snapshot.predict(*reference)
    assert np.allclose(variance, raw.var(axis=1) / (var[:, None] + 1e-8), rtol=1e-4)


def test_publish_without_reference_pairs_starts_at_zero_mean_unit_variance() -> None:
    joint = JointReward()
    joint.publish(_snapshot(), np.zeros((0, OBS_DIM)), np.zeros((0, ACT_DIM)))
    mean, var, _ = _stats_of(joint)
    assert np.array_equal(mean, [0.0, 0.0]) and np.array_equal(var, [1.0, 1.0])


def test_scoring_folds_the_batch_into_the_running_statistics() -> None:
    joint = JointReward()
    snapshot = _snapshot()
    reference, batch = _pairs(300, 2), _pairs(200, 3, shift=2.0)
    joint.publish(snapshot, *reference)
    z, _ = joint.standardised(*batch)  # update=True by default: the VecEnv wrapper's path
    both = np.concatenate([snapshot.predict(*reference), snapshot.predict(*batch)], axis=2).mean(axis=1)
    mean, var, count = _stats_of(joint)
    assert count == pytest.approx(500, abs=1e-3)
    assert np.allclose(mean, both.mean(axis=1), rtol=1e-5, atol=1e-6)
    assert np.allclose(var, both.var(axis=1), rtol=1e-3, atol=1e-6)
    # the batch is standardised with the statistics that already include it
    expected = (snapshot.predict(*batch).mean(axis=1) - mean[:, None]) / np.sqrt(var + 1e-8)[:, None]
    assert np.allclose(z, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_mean_over_is_ndarray_mean_on_every_axis(dtype: type) -> None:
    values = np.random.default_rng(0).standard_normal((6, 4, 5)).astype(dtype) * 3 + 1
    for axis in range(values.ndim):
        means = mean_over(values, axis)
        assert means.dtype == values.dtype
        np.testing.assert_allclose(means, values.mean(axis=axis), rtol=1e-6)


def test_update_false_does_not_move_the_statistics() -> None:
    joint = JointReward(Combination.INVERSE_VARIANCE)
    joint.publish(_snapshot(), *_pairs(100, 4))
    before = _stats_of(joint)
    batch = _pairs(64, 5, shift=3.0)
    first = joint(*batch, update=False)
    z, _ = joint.standardised(*batch, update=False)
    after = _stats_of(joint)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]) and before[2] == after[2]
    assert np.array_equal(joint(*batch, update=False), first), "the same pairs score the same"
    assert joint.lock_wait_s == 0.0, "evaluation does not count as the scoring path's wait"
    joint(*batch)  # the default path does move them
    assert _stats_of(joint)[2] == pytest.approx(before[2] + 64)
    assert not np.allclose(_stats_of(joint)[0], before[0])
    assert z.shape == (2, 64)


def test_publish_with_stats_uses_the_given_statistics() -> None:
    joint = JointReward()
    snapshot = _snapshot(version=7)
    mean, var = np.array([0.5, 20.0]), np.array([4.0, 900.0])
    joint.publish_with_stats(snapshot, mean, var, 1234.0)
    mean[:] = 0.0  # copied in: the caller's arrays are not the running statistics
    stats_mean, stats_var, count = _stats_of(joint)
    assert np.array_equal(stats_mean, [0.5, 20.0]) and np.array_equal(stats_var, [4.0, 900.0]) and count == 1234.0
    obs, act = _pairs(10, 6)
    z, variance = joint.standardised(obs, act, update=False)
    raw = snapshot.predict(obs, act)
    scale = np.sqrt(np.array([4.0, 900.0]) + 1e-8)[:, None]
    assert np.allclose(z, (raw.mean(axis=1) - np.array([[0.5], [20.0]])) / scale, rtol=1e-5, atol=1e-6)
    assert np.allclose(variance, raw.var(axis=1) / scale**2, rtol=1e-5)
    assert joint.version == 7


def test_publish_with_stats_rejects_statistics_of_another_number_of_types() -> None:
    joint = JointReward()
    with pytest.raises(ValueError, match="2 trained types"):
        joint.publish_with_stats(_snapshot(), np.zeros(3), np.ones(3), 10.0)
    with pytest.raises(ValueError, match="2 trained types"):
        joint.publish_with_stats(_snapshot(), np.zeros(2), np.ones(()), 10.0)
    assert joint.snapshot is None, "a rejected publication changes nothing"


def test_a_new_publication_replaces_model_and_statistics() -> None:
    joint = JointReward()
    joint.publish(_snapshot(version=1), *_pairs(50, 7))
    joint(*_pairs(50, 8))
    second = _snapshot(version=2, types=(FeedbackType.DESCRIPTION,))
    joint.publish(second, *_pairs(50, 9))
    mean, _, count = _stats_of(joint)
    assert joint.version == 2 and mean.shape == (1,) and count == pytest.approx(50, abs=1e-3)
    assert joint.standardised(*_pairs(4, 10))[0].shape == (1, 4)


# --- combining types -------------------------------------------------------------------------


def test_mean_combination_averages_the_types() -> None:
    z = np.array([[1.0, -2.0, 0.5], [3.0, 2.0, -0.5]])
    variance = np.array([[0.01, 5.0, 1.0], [1.0, 1.0, 1.0]])
    joint = combine(z, variance, Combination.MEAN)
    assert joint.dtype == np.float32 and np.allclose(joint, [2.0, 0.0, 0.0])


def test_inverse_variance_weights_each_type_by_one_over_its_variance() -> None:
    z = np.array([[1.0, 1.0, 2.0], [-1.0, -1.0, 4.0]])
    variance = np.array([[0.01, 1.0, 0.5], [1.0, 1.0, 0.25]])
    joint = combine(z, variance, Combination.INVERSE_VARIANCE)
    # weights 100 : 1, then 1 : 1, then 2 : 4
    assert np.allclose(joint, [(100 * 1.0 - 1.0) / 101, 0.0, (2 * 2.0 + 4 * 4.0) / 6], rtol=1e-6)
    assert joint[0] > 0.97, "the much more certain type takes nearly all the weight"


def test_inverse_variance_floors_tiny_variances() -> None:
    z = np.array([[1.0, 1.0], [-1.0, -1.0]])
    variance = np.array([[0.0, 0.0], [1e-9, 1.0]])
    joint = combine(z, variance, Combination.INVERSE_VARIANCE)
    weight = 1.0 / VARIANCE_FLOOR
    # both below the floor: equal weights; zero variance does not take all the weight
    assert np.allclose(joint, [0.0, (weight - 1.0) / (weight + 1.0)], rtol=1e-6)
    assert np.isfinite(joint).all()


def test_equal_variances_make_inverse_variance_the_mean() -> None:
    rng = np.random.default_rng(0)
    z, variance = rng.normal(size=(3, 20)), np.full((3, 20), 0.7)
    assert np.allclose(combine(z, variance, "inverse_variance"), combine(z, variance, "mean"), atol=1e-6)


def test_combination_names_select_the_same_rule_as_the_members() -> None:
    z = np.array([[1.0], [-1.0]])
    variance = np.array([[0.01], [1.0]])
    assert combine(z, variance, "mean")[0] == pytest.approx(0.0)
    assert combine(z, variance, "inverse_variance")[0] == pytest.approx(99 / 101)
    with pytest.raises(ValueError):
        combine(z, variance, "median")


def test_no_types_combine_to_zeros() -> None:
    for combination in Combination:
        assert np.array_equal(combine(np.zeros((0, 4)), np.zeros((0, 4)), combination), np.zeros(4))


def test_joint_reward_is_the_combination_of_its_standardised_types() -> None:
    obs, act = _pairs(40, 11)
    for combination in Combination:
        joint = JointReward(combination)
        joint.publish(_snapshot(), *_pairs(200, 12))
        z, variance = joint.standardised(obs, act, update=False)
        expected = np.maximum(combine(z, variance, combination) + REWARD_SHIFT, 0.0)  # the default shift
        assert np.allclose(joint(obs, act, update=False), expected)
    assert JointReward("inverse_variance").combination is Combination.INVERSE_VARIANCE


def test_the_joint_reward_is_shifted_positive_and_clipped_at_zero() -> None:
    """Standardised rewards have mean 0: shifted by ``shift`` and clipped at 0 they are almost all
    positive (being alive is worth something), in the same order; no model still gives zeros."""
    observations, actions = _pairs(500, seed=0)
    unshifted, shifted = JointReward(shift=0.0), JointReward(shift=REWARD_SHIFT)
    assert (shifted(observations, actions) == 0).all()
    for joint in (unshifted, shifted):
        joint.publish(_snapshot(), observations, actions)
    z = unshifted(observations, actions, update=False)
    r = shifted(observations, actions, update=False)
    np.testing.assert_allclose(r, np.maximum(z + REWARD_SHIFT, 0.0), rtol=1e-6, atol=1e-6)
    assert abs(float(z.mean())) < 0.1 and (r > 0).mean() > 0.95
    assert (np.argsort(z[r > 0]) == np.argsort(r[r > 0])).all()


def test_unclipped_the_shift_keeps_every_steps_order() -> None:
    """Without the clip no two steps below ``-shift`` std pay alike: the reward is ``z + shift``."""
    observations, actions = _pairs(500, seed=0)
    unshifted, unclipped = JointReward(shift=0.0), JointReward(shift=0.5, clip=False)
    for joint in (unshifted, unclipped):
        joint.publish(_snapshot(), observations, actions)
    z = unshifted(observations, actions, update=False)
    r = unclipped(observations, actions, update=False)
    np.testing.assert_allclose(r, z + 0.5, rtol=1e-6, atol=1e-6)
    assert (r < 0).mean() > 0.1, "few steps below -shift std: the clip would hardly have bound"
    config = LearnerConfig(reward_clip=False, reward_shift=1.5, gate_power=2.0)
    built = JointReward.of(config)
    assert (built.clip, built.shift, built.gate_power, built.combination) == (False, 1.5, 2.0, config.combination)


def test_a_learnt_shift_pays_each_snapshots_own_level_and_the_fixed_shift_before_it_is_identified() -> None:
    observations, actions = _pairs(300, seed=5)
    unshifted, learnt = JointReward(shift=0.0), JointReward(shift=REWARD_SHIFT, clip=False, learn_shift=True)
    unshifted.publish(_snapshot(), observations, actions)
    z = unshifted(observations, actions, update=False)
    learnt.publish(_snapshot(), observations, actions)  # no level yet (none fitted where nothing ends early)
    assert learnt.current_shift == REWARD_SHIFT
    np.testing.assert_allclose(learnt(observations, actions, update=False), z + REWARD_SHIFT, rtol=1e-6, atol=1e-6)
    nothing_before = JointReward(shift=0.0, clip=False, learn_shift=True)  # H9k-H9l's runs: 0 until identified
    nothing_before.publish(_snapshot(), observations, actions)
    np.testing.assert_allclose(nothing_before(observations, actions, update=False), z, rtol=1e-6, atol=1e-6)
    learnt.publish(replace(_snapshot(), level=3.5), observations, actions)
    assert learnt.current_shift == 3.5 and learnt.shift_of(replace(_snapshot(), level=-1.0)) == -1.0
    np.testing.assert_allclose(learnt(observations, actions, update=False), z + 3.5, rtol=1e-6, atol=1e-6)
    fixed = JointReward(shift=1.5, clip=False)
    fixed.publish(replace(_snapshot(), level=3.5), observations, actions)  # a level is ignored unless learnt
    assert fixed.current_shift == 1.5
    assert JointReward.of(LearnerConfig(learn_shift=True)).learn_shift


def test_combined_raw_scores_unpublished_models_as_publication_will() -> None:
    observations, actions = _pairs(200, seed=6)
    snapshot, published = _snapshot(), JointReward(Combination.INVERSE_VARIANCE, shift=0.0)
    published.publish(snapshot, observations, actions)
    stats = published.stats()
    assert stats is not None
    raw = snapshot.encoder.raw(observations, actions)
    scored = JointReward(Combination.INVERSE_VARIANCE).combined_raw(snapshot, stats)(raw)
    np.testing.assert_allclose(scored, published(observations, actions, update=False), rtol=1e-5, atol=1e-5)


def test_a_gate_of_zero_leaves_its_type_out_of_either_combination() -> None:
    z = np.array([[1.0, 2.0], [-5.0, 7.0]])
    variance = np.array([[0.5, 0.5], [0.01, 0.01]])
    for combination in Combination:
        np.testing.assert_allclose(combine(z, variance, combination, np.array([1.0, 0.0])), z[0], rtol=1e-6)


def test_gates_weigh_the_mean_and_multiply_the_inverse_variances() -> None:
    z = np.array([[1.0], [4.0]])
    variance = np.array([[1.0], [0.5]])
    gates = np.array([3.0, 1.0])
    np.testing.assert_allclose(combine(z, variance, Combination.MEAN, gates), [(3 * 1 + 4) / 4], rtol=1e-6)
    weights = gates / variance[:, 0]
    expected = (weights * z[:, 0]).sum() / weights.sum()
    np.testing.assert_allclose(combine(z, variance, Combination.INVERSE_VARIANCE, gates), [expected], rtol=1e-6)
    np.testing.assert_allclose(combine(z, variance, Combination.MEAN, None), [2.5], rtol=1e-6)


def test_gate_power_sharpens_the_combination_but_not_the_gates_the_chooser_sees() -> None:
    snapshot = replace(_snapshot(), gates=(0.8, 0.4))
    observations, actions = _pairs(64, seed=3)
    scores = {}
    for power in (1.0, 4.0):
        joint = JointReward(Combination.MEAN, shift=0.0, gate_power=power)
        joint.publish(snapshot, observations, actions)
        z, variance, weights = joint.scored(observations, actions, update=False)
        np.testing.assert_allclose(weights, np.array([0.8, 0.4]) ** power)
        np.testing.assert_allclose(joint.gates_of(joint.snapshot), [0.8, 0.4])  # the type choice's view
        scores[power] = joint(observations, actions, update=False)
        np.testing.assert_allclose(scores[power], combine(z, variance, Combination.MEAN, weights), rtol=1e-6)
    # weights 2:1 at power 1, 16:1 at power 4: the joint moves towards the first type's scores
    first = joint.standardised(observations, actions, update=False)[0][0]
    assert np.abs(scores[4.0] - first).mean() < np.abs(scores[1.0] - first).mean()


def test_a_negative_gate_power_is_refused() -> None:
    with pytest.raises(ValueError, match="gate_power"):
        JointReward(gate_power=-1.0)
