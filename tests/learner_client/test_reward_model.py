"""Reward models: Masksembles masks, the masked MLP, the stacked net, features, and the losses."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from learner_client.reward.losses import preference_loss, regression_loss, set_values
from learner_client.reward.model import (
    FeatureEncoder,
    MaskedMLP,
    RewardNetConfig,
    TypedRewardNet,
    masksembles_masks,
)

SMALL = RewardNetConfig(hidden=(16, 12), n_masks=4, scale=1.8, seed=3)


# --- Masksembles masks -----------------------------------------------------------------------


@pytest.mark.parametrize(("width", "n_masks", "scale"), [(128, 4, 1.8), (64, 4, 1.8), (32, 4, 2.5), (100, 3, 1.5)])
def test_masks_are_binary_of_exact_width_and_every_unit_is_used(width: int, n_masks: int, scale: float) -> None:
    masks = masksembles_masks(width, n_masks, scale, np.random.default_rng(0))
    assert masks.shape == (n_masks, width) and masks.dtype == np.float32
    assert set(np.unique(masks)) == {0.0, 1.0}
    assert masks.any(axis=0).all(), "a unit no mask keeps is a wasted unit"
    assert len({row.tobytes() for row in masks}) == n_masks, "masks must differ, or the ensemble is one model"


@pytest.mark.parametrize(("width", "n_masks", "scale"), [(128, 4, 1.8), (256, 4, 1.8), (64, 4, 2.5), (100, 3, 1.5)])
def test_each_mask_keeps_about_width_over_scale_units(width: int, n_masks: int, scale: float) -> None:
    masks = masksembles_masks(width, n_masks, scale, np.random.default_rng(1))
    kept = masks.sum(axis=1)
    assert (kept == kept[0]).all(), "every mask keeps the same number of units"
    # the pool of round(keep * scale) loses the units no mask drew, so keep / width is a little
    # above 1 / scale: by the factor 1 / (1 - (1 - 1/scale)^n) of the expected surviving width
    expected = width / (scale * (1.0 - (1.0 - 1.0 / scale) ** n_masks))
    assert abs(kept[0] - expected) <= 2.0
    assert abs(kept[0] - width / scale) <= 0.15 * width / scale  # 4 % above at the paper's 1.8, 13 % at 2.5
    assert kept[0] < width


def test_masks_are_deterministic_per_seed() -> None:
    first = masksembles_masks(128, 4, 1.8, np.random.default_rng(7))
    again = masksembles_masks(128, 4, 1.8, np.random.default_rng(7))
    other = masksembles_masks(128, 4, 1.8, np.random.default_rng(8))
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)


def test_one_mask_or_scale_one_keeps_every_unit() -> None:
    assert np.array_equal(masksembles_masks(10, 1, 1.8, np.random.default_rng(0)), np.ones((1, 10)))
    assert np.array_equal(masksembles_masks(10, 4, 1.0, np.random.default_rng(0)), np.ones((4, 10)))


@pytest.mark.parametrize(("width", "n_masks", "scale"), [(3, 4, 1.8), (16, 4, 0.9)])
def test_impossible_masks_are_rejected(width: int, n_masks: int, scale: float) -> None:
    with pytest.raises(ValueError, match="masks need"):
        masksembles_masks(width, n_masks, scale, np.random.default_rng(0))


# --- MaskedMLP -------------------------------------------------------------------------------


def _by_hand(model: MaskedMLP, x: torch.Tensor, mask_index: int) -> torch.Tensor:
    """The MLP of ``model`` with hidden layer ``i`` gated by ``mask{i}[mask_index]``, written out."""
    linears: list[torch.nn.Linear] = list(model.layers)  # type: ignore[arg-type]
    h = x
    for i, layer in enumerate(linears[:-1]):
        h = torch.relu(h @ layer.weight.T + layer.bias) * model.masks()[i][mask_index, 0]
    return (h @ linears[-1].weight.T + linears[-1].bias)[:, 0]


def test_masked_mlp_sends_row_m_through_mask_m() -> None:
    model = MaskedMLP(6, SMALL)
    x = torch.randn(SMALL.n_masks, 5, 6, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(x)
        assert out.shape == (SMALL.n_masks, 5)
        for m in range(SMALL.n_masks):
            assert torch.allclose(out[m], _by_hand(model, x[m], m), atol=1e-6)
        # the same input through every mask: the masks make the members disagree
        same = model(x[:1].expand(SMALL.n_masks, -1, -1))
    assert all(not torch.allclose(same[0], same[m]) for m in range(1, SMALL.n_masks))


def test_masked_mlp_has_one_mask_buffer_per_hidden_layer_and_is_seeded() -> None:
    model = MaskedMLP(6, SMALL)
    assert [mask.shape for mask in model.masks()] == [(4, 1, 16), (4, 1, 12)]
    assert {f"mask{i}" for i in range(2)} <= set(model.state_dict())  # masks travel with the weights
    x = torch.randn(4, 3, 6)
    with torch.no_grad():
        assert torch.equal(model(x), MaskedMLP(6, SMALL)(x))
        other = MaskedMLP(6, RewardNetConfig(hidden=(16, 12), seed=4))
        assert not torch.allclose(model(x), other(x))
        assert not torch.equal(model.masks()[0], other.masks()[0])


def test_masked_mlp_does_not_touch_the_global_torch_generator() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    MaskedMLP(6, SMALL)
    assert torch.equal(torch.rand(3), expected)


# --- TypedRewardNet --------------------------------------------------------------------------


def _models(n: int, input_dim: int = 6) -> list[MaskedMLP]:
    return [MaskedMLP(input_dim, RewardNetConfig(hidden=(16, 12), seed=10 + i)) for i in range(n)]


def test_stacked_prediction_equals_each_models_own_output_for_every_mask() -> None:
    models = _models(3)
    net = TypedRewardNet(models).eval()
    features = torch.randn(9, 6, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        stacked = net.predict(features)
        assert stacked.shape == (3, 4, 9)
        for t, model in enumerate(models):
            own = model(features.expand(model.n_masks, -1, -1))
            assert torch.allclose(stacked[t], own, atol=1e-5)
            for m in range(model.n_masks):
                assert torch.allclose(stacked[t, m], _by_hand(model, features, m), atol=1e-5)


def test_prediction_computes_only_each_masks_units_and_pads_unequal_masks_exactly() -> None:
    """Masks keep a few units more or fewer from type to type (here 73-75 of 128): the shorter ones
    are padded with zeros, and every type and mask still scores as its own model does."""
    models = [MaskedMLP(6, RewardNetConfig(hidden=(128, 128), seed=seed)) for seed in range(6)]
    kept = [{int(getattr(m, f"mask{i}").sum(dim=-1).max()) for m in models} for i in (0, 1)]
    assert len(kept[0]) > 1 or len(kept[1]) > 1, "the precondition: types whose masks keep different numbers of units"
    net = TypedRewardNet(models).eval()
    features = torch.randn(5, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        stacked = net.predict(features)
        for t, model in enumerate(models):
            assert torch.allclose(stacked[t], model(features.expand(model.n_masks, -1, -1)), atol=1e-5)
    np.testing.assert_allclose(net.predict_few(features.numpy()), stacked.numpy(), rtol=1e-5, atol=1e-6)
    hidden_to_hidden = net._sliced[1][0]  # type: ignore[index]
    assert tuple(hidden_to_hidden.shape) == (6, 4, max(kept[0]), max(kept[1])) and max(kept[1]) < 100


def test_stacked_forward_sends_row_t_m_through_type_t_mask_m() -> None:
    models = _models(2)
    net = TypedRewardNet(models)
    x = torch.randn(2, 4, 5, 6, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        out = net(x)
        for t, model in enumerate(models):
            assert torch.allclose(out[t], model(x[t]), atol=1e-5)


def test_stacked_net_is_a_copy_that_later_training_does_not_move() -> None:
    models = _models(2)
    net = TypedRewardNet(models)
    features = torch.randn(4, 6)
    with torch.no_grad():
        before = net.predict(features).clone()
        for model in models:
            for parameter in model.parameters():
                parameter.add_(1.0)
        assert torch.equal(net.predict(features), before)
    assert not any(p.requires_grad for p in net.buffers())


@pytest.mark.parametrize("rows", [1, 3, 4])
def test_numpy_scoring_of_a_few_rows_equals_torchs_for_every_type_and_mask(rows: int) -> None:
    net = TypedRewardNet(_models(3)).eval()
    features = torch.randn(rows, 6, generator=torch.Generator().manual_seed(rows))
    with torch.no_grad():
        expected = net.predict(features).numpy()
    few = net.predict_few(features.numpy())
    assert few.shape == (3, 4, rows) and few.dtype == np.float32
    np.testing.assert_allclose(few, expected, rtol=1e-5, atol=1e-6)


def test_snapshot_scores_a_step_and_a_large_batch_alike() -> None:
    from learner_client.reward.joint import FEW_ROWS, RewardSnapshot
    from protocol import FeedbackType

    encoder = FeatureEncoder((4,), 2, None)
    types = (FeedbackType.RATING, FeedbackType.COMPARISON)
    snapshot = RewardSnapshot(1, TypedRewardNet(_models(2)).eval(), encoder, types)
    rng = np.random.default_rng(0)
    observations, actions = rng.standard_normal((3 * FEW_ROWS, 4)), rng.standard_normal((3 * FEW_ROWS, 2))
    whole = snapshot.predict(observations, actions)  # torch
    steps = [snapshot.predict(observations[i : i + FEW_ROWS], actions[i : i + FEW_ROWS])  # numpy
             for i in range(0, len(observations), FEW_ROWS)]  # fmt: skip
    np.testing.assert_allclose(np.concatenate(steps, axis=2), whole, rtol=1e-5, atol=1e-6)


def test_stacked_net_needs_a_model() -> None:
    with pytest.raises(ValueError, match="at least one"):
        TypedRewardNet([])


# --- FeatureEncoder --------------------------------------------------------------------------


def test_continuous_features_are_observation_then_action() -> None:
    encoder = FeatureEncoder((11,), 3, None)
    assert encoder.dim == 14
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(7, 11)), rng.uniform(-1, 1, size=(7, 3)).astype(np.float32)
    raw = encoder.raw(obs, act)
    assert raw.shape == (7, 14) and raw.dtype == np.float32
    assert np.allclose(raw[:, :11], obs) and np.array_equal(raw[:, 11:], act)
    # leading batch axes are kept (the VecEnv's (n_envs, ...) or (segments, steps, ...))
    assert encoder.raw(obs.reshape(7, 1, 11), act.reshape(7, 1, 3)).shape == (7, 1, 14)
    assert np.array_equal(encoder(obs, act), raw), "unfitted, the encoder is the identity"


def test_discrete_actions_are_one_hot() -> None:
    encoder = FeatureEncoder((4,), 1, 5)
    assert (encoder.action_dim, encoder.dim) == (5, 9)
    raw = encoder.raw(np.zeros((5, 4)), np.array([0, 1, 2, 3, 4], dtype=np.int64))
    assert np.array_equal(raw[:, 4:], np.eye(5, dtype=np.float32))


def test_a_fractional_mean_index_mixes_the_two_neighbouring_one_hots() -> None:
    encoder = FeatureEncoder((4,), 1, 5)
    raw = encoder.raw(np.zeros((4, 4)), np.array([1.25, 3.0, 3.5, 0.9]))
    assert np.allclose(raw[0, 4:], [0.0, 0.75, 0.25, 0.0, 0.0])
    assert np.allclose(raw[1, 4:], [0.0, 0.0, 0.0, 1.0, 0.0])
    assert np.allclose(raw[2, 4:], [0.0, 0.0, 0.0, 0.5, 0.5])
    assert np.allclose(raw[3, 4:], [0.1, 0.9, 0.0, 0.0, 0.0])
    # a cluster whose members took actions 1, 1, 1 and 2 has mean index 1.25: the same features
    members = encoder.raw(np.zeros((4, 4)), np.array([1, 1, 1, 2])).mean(axis=0)
    assert np.allclose(members, raw[0])
    # out-of-range means are clipped to the nearest action
    ends = encoder.raw(np.zeros((2, 4)), np.array([-0.5, 4.0]))
    assert np.allclose(ends[:, 4:], np.eye(5)[[0, 4]])


def test_highway_observations_are_flattened_row_major() -> None:
    encoder = FeatureEncoder((5, 5), 1, 5)
    assert encoder.dim == 30
    obs = np.arange(3 * 25, dtype=np.float64).reshape(3, 5, 5)
    raw = encoder.raw(obs, np.array([4, 0, 2]))
    assert raw.shape == (3, 30)
    assert np.array_equal(raw[:, :25], obs.reshape(3, 25))
    assert np.array_equal(raw[:, 25:].argmax(axis=1), [4, 0, 2])
    assert np.array_equal(encoder.raw(obs[2], np.array(2)), raw[2]), "one observation, no batch axis"


def test_fit_standardises_each_feature_and_floors_constant_ones() -> None:
    encoder = FeatureEncoder((3,), 2, None)
    rng = np.random.default_rng(0)
    obs = rng.normal(loc=[5.0, -2.0, 0.0], scale=[3.0, 0.1, 1.0], size=(2000, 3))
    act = np.column_stack([rng.uniform(-1, 1, 2000), np.full(2000, 0.5)])  # the last one never changes
    encoder.fit(encoder.raw(obs, act))
    z = encoder(obs, act)
    assert np.allclose(z.mean(axis=0), 0.0, atol=1e-4)
    assert np.allclose(z.std(axis=0)[:4], 1.0, atol=1e-3)
    assert encoder.std[4] == pytest.approx(1e-3) and np.allclose(z[:, 4], 0.0)
    mean = encoder.mean.copy()
    encoder.fit(np.zeros((0, 5), dtype=np.float32))  # nothing to fit on: keep what there is
    assert np.array_equal(encoder.mean, mean)


def test_standardisation_state_round_trips_and_is_a_copy() -> None:
    encoder = FeatureEncoder((5, 5), 1, 5)
    rng = np.random.default_rng(1)
    obs, act = rng.normal(size=(50, 5, 5)), rng.integers(0, 5, size=50)
    encoder.fit(encoder.raw(obs, act))
    state = encoder.state()
    restored = FeatureEncoder((5, 5), 1, 5)
    restored.load_state(state)
    assert np.array_equal(restored(obs, act), encoder(obs, act))
    state["mean"][:] = 100.0  # the state is a copy: changing it does not move the encoder
    assert not np.allclose(encoder.mean, 100.0)


# --- losses ----------------------------------------------------------------------------------


def test_set_values_sum_weighted_rewards_and_ignore_padding() -> None:
    rewards = torch.tensor([[1.0, 2.0, 3.0, 1e6], [4.0, -1.0, 1e6, -1e6]], requires_grad=True)
    weights = torch.tensor([[1.0, 1.0, 1.0, 0.0], [0.5, 0.5, 0.0, 0.0]])
    values = set_values(rewards, weights)
    assert torch.allclose(values, torch.tensor([6.0, 1.5]))
    values.sum().backward()
    assert rewards.grad is not None
    assert torch.equal(rewards.grad, weights), "padding (weight 0) gets no gradient"
    # leading axes broadcast: (masks, items, pairs) against (items, pairs)
    stacked = torch.stack([rewards.detach(), 2 * rewards.detach()])
    assert torch.allclose(set_values(stacked, weights), torch.tensor([[6.0, 1.5], [12.0, 3.0]]))


def test_regression_loss_is_the_mean_squared_error() -> None:
    values = torch.tensor([0.5, -1.0, 2.0], requires_grad=True)
    targets = torch.tensor([1.0, -1.0, 0.0])
    loss = regression_loss(values, targets)
    assert loss.item() == pytest.approx((0.25 + 0.0 + 4.0) / 3)
    loss.backward()
    assert values.grad is not None
    assert torch.allclose(values.grad, 2 * (values.detach() - targets) / 3)


def test_preference_loss_matches_bradley_terry_by_hand() -> None:
    first = torch.tensor([2.0, 0.0, 1.0], requires_grad=True)
    second = torch.tensor([0.0, 1.0, 1.5], requires_grad=True)
    p_first = torch.tensor([1.0, 0.0, 0.5])
    loss = preference_loss(first, second, p_first)
    # -[p log s(d) + (1 - p) log(1 - s(d))] with d = first - second, averaged
    d = [2.0, -1.0, -0.5]
    by_hand = [math.log1p(math.exp(-2.0)), math.log1p(math.exp(-1.0)), 0.5 * math.log1p(math.exp(0.5))]
    by_hand[2] += 0.5 * math.log1p(math.exp(-0.5))
    assert loss.item() == pytest.approx(sum(by_hand) / 3, rel=1e-6)
    loss.backward()
    assert first.grad is not None and second.grad is not None
    sigmoid = torch.sigmoid(torch.tensor(d))
    assert torch.allclose(first.grad, (sigmoid - p_first) / 3, atol=1e-7)
    assert torch.allclose(second.grad, -(sigmoid - p_first) / 3, atol=1e-7)


def test_a_tie_is_cheapest_at_equal_values() -> None:
    """An "equal" answer (0.5) pulls two values together: least loss, log 2, where they are equal."""
    half = torch.tensor([0.5])
    second = torch.tensor([0.3])
    first = torch.tensor([0.3], requires_grad=True)
    loss = preference_loss(first, second, half)
    assert loss.item() == pytest.approx(math.log(2.0))
    loss.backward()
    assert first.grad is not None and first.grad.abs().item() < 1e-7
    losses = [preference_loss(torch.tensor([0.3 + d]), second, half).item() for d in (-1.0, -0.1, 0.1, 1.0)]
    assert all(value > math.log(2.0) for value in losses)
    assert losses[0] == pytest.approx(losses[3]) and losses[1] == pytest.approx(losses[2])


def test_a_clear_preference_keeps_pushing_the_preferred_side_up() -> None:
    losses = [preference_loss(torch.tensor([d]), torch.tensor([0.0]), torch.tensor([1.0])).item() for d in range(-3, 4)]
    assert all(a > b for a, b in itertools.pairwise(losses))
