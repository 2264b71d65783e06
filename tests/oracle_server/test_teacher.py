"""The simulated teacher: the paper's truncated-Gaussian noise and B-Pref's irrationalities."""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np
import pytest

from oracle_server.teacher import ComparedValues, Teacher, TeacherConfig, truncated_normal
from protocol import Preference

BETAS = (0.05, 0.2, 0.5)


def _teacher(**config: Any) -> Teacher:
    return Teacher(TeacherConfig(**config), gamma=0.99)


# --- no noise at beta = 0 --------------------------------------------------------------------


def test_beta_zero_leaves_values_ratings_and_demonstrations_unchanged() -> None:
    teacher = _teacher(beta=0.0)
    rng = teacher.rng("q")
    values = np.array([-3.0, 0.25, 7.5, 1e6])
    assert np.array_equal(teacher.perturb(values, -5.0, 10.0, rng), values)
    assert [teacher.rating(r, rng) for r in range(1, 11)] == list(range(1, 11))
    observations = np.random.default_rng(0).normal(size=(20, 11))
    actions = np.random.default_rng(1).uniform(-1, 1, size=(20, 3)).astype(np.float32)
    obs, act = teacher.perturb_demonstration(
        observations,
        actions,
        np.ones(11),
        (observations.min(0), observations.max(0)),
        np.ones(3),
        (-np.ones(3), np.ones(3)),
        rng,
    )
    assert np.array_equal(obs, observations) and np.array_equal(act, actions) and act.dtype == np.float32


def test_beta_zero_draws_nothing() -> None:
    """No noise means no draws: the answers cannot depend on the query id."""
    teacher = _teacher(beta=0.0)
    rng = teacher.rng("q")
    state = rng.bit_generator.state
    teacher.perturb(np.array([1.0, 2.0]), 0.0, 3.0, rng)
    teacher.rating(4, rng)
    teacher.prefer(1.0, 2.0, 1.0, rng)
    assert rng.bit_generator.state == state


# --- noise grows with beta -------------------------------------------------------------------


def _mean_abs_value_noise(beta: float) -> float:
    teacher = _teacher(beta=beta, seed=1)
    values = np.full(4000, 5.0)
    return float(np.mean(np.abs(teacher.perturb(values, 0.0, 10.0, teacher.rng("noise")) - values)))


def _mean_abs_rating_noise(beta: float) -> float:
    teacher = _teacher(beta=beta, seed=1)
    rng = teacher.rng("noise")
    return float(np.mean([abs(teacher.rating(5, rng) - 5) for _ in range(1500)]))


def _mean_abs_demonstration_noise(beta: float) -> float:
    teacher = _teacher(beta=beta, seed=1)
    observations = np.zeros((200, 6))
    actions = np.zeros((200, 2), dtype=np.float32)
    obs, act = teacher.perturb_demonstration(
        observations,
        actions,
        np.full(6, 2.0),
        (np.full(6, -5.0), np.full(6, 5.0)),
        np.full(2, 0.5),
        (-np.ones(2), np.ones(2)),
        teacher.rng("noise"),
    )
    return float(np.mean(np.abs(obs))) + float(np.mean(np.abs(act)))


@pytest.mark.parametrize(
    "noise",
    [_mean_abs_value_noise, _mean_abs_rating_noise, _mean_abs_demonstration_noise],
    ids=["value", "rating", "demo"],
)
def test_noise_grows_with_beta(noise: Any) -> None:
    levels = [noise(beta) for beta in BETAS]
    assert levels[0] > 0
    assert levels[0] < levels[1] < levels[2], levels


def test_value_noise_sigma_is_beta_times_the_range() -> None:
    """Well inside the range, the truncated Gaussian is nearly untruncated: std ~= beta * |high - low|."""
    teacher = _teacher(beta=0.01, seed=2)
    values = np.full(20000, 50.0)
    noisy = teacher.perturb(values, 0.0, 100.0, teacher.rng("sigma"))
    assert np.std(noisy - values) == pytest.approx(1.0, rel=0.05)
    assert np.mean(noisy - values) == pytest.approx(0.0, abs=0.05)


# --- truncation --------------------------------------------------------------------------------


def test_truncated_normal_stays_within_its_bounds() -> None:
    rng = np.random.default_rng(0)
    mean = rng.uniform(-1.0, 1.0, size=5000)
    low, high = np.full(5000, -1.0), np.full(5000, 1.0)
    samples = truncated_normal(mean, 10.0, low, high, rng)
    assert samples.min() >= -1.0 and samples.max() <= 1.0
    assert np.mean(np.abs(samples - mean)) > 0.3  # and a wide sigma really spreads them


def test_truncated_normal_with_zero_sigma_or_an_empty_range_returns_the_mean() -> None:
    rng = np.random.default_rng(0)
    mean = np.array([0.5, 2.0, -1.0])
    assert np.array_equal(truncated_normal(mean, 0.0, -5.0, 5.0, rng), mean)
    assert np.array_equal(truncated_normal(mean, np.array([0.0, 1.0, 0.0]), 2.0, 2.0, rng)[[0, 2]], mean[[0, 2]])


def test_value_noise_respects_the_range() -> None:
    teacher = _teacher(beta=3.0, seed=4)
    values = np.linspace(-2.0, 8.0, 1000)
    noisy = teacher.perturb(values, -2.0, 8.0, teacher.rng("bounds"))
    assert noisy.min() >= -2.0 and noisy.max() <= 8.0


def test_demonstration_noise_respects_state_and_action_bounds() -> None:
    teacher = _teacher(beta=2.0, seed=5)
    rng = np.random.default_rng(0)
    observations = rng.uniform(-1.0, 1.0, size=(300, 4))
    actions = rng.uniform(-0.4, 0.4, size=(300, 3)).astype(np.float32)
    obs_bounds = (np.full(4, -1.0), np.full(4, 1.0))
    act_bounds = (np.full(3, -0.4), np.full(3, 0.4))
    obs, act = teacher.perturb_demonstration(
        observations, actions, np.ones(4), obs_bounds, np.ones(3), act_bounds, teacher.rng("demo")
    )
    assert obs.min() >= -1.0 and obs.max() <= 1.0
    assert act.dtype == np.float32 and act.min() >= -0.4 and act.max() <= 0.4
    assert not np.array_equal(obs, observations) and not np.array_equal(act, actions)


def test_demonstration_noise_leaves_discrete_actions_alone() -> None:
    teacher = _teacher(beta=0.5, seed=5)
    actions = np.array([0, 3, 1, 4], dtype=np.int64)
    _, act = teacher.perturb_demonstration(
        np.zeros((4, 2)), actions, np.ones(2), (-np.ones(2), np.ones(2)), None, None, teacher.rng("discrete")
    )
    assert np.array_equal(act, actions) and act.dtype == np.int64


def test_noisy_ratings_are_integers_in_1_to_10() -> None:
    teacher = _teacher(beta=0.5, seed=6)
    rng = teacher.rng("ratings")
    ratings = [teacher.rating(r, rng) for r in (1, 10) * 500]
    assert all(type(r) is int and 1 <= r <= 10 for r in ratings)
    assert len(set(ratings)) > 5  # beta = 0.5 spreads them far


# --- pairwise choices --------------------------------------------------------------------------


def test_differences_below_a_tenth_of_the_std_are_equal() -> None:
    teacher = _teacher()
    rng = teacher.rng("equal")
    scale = 20.0  # threshold: 0.1 * 20 = 2
    assert teacher.prefer(10.0, 10.0, scale, rng) is Preference.EQUAL
    assert teacher.prefer(10.0, 11.99, scale, rng) is Preference.EQUAL
    assert teacher.prefer(11.99, 10.0, scale, rng) is Preference.EQUAL
    assert teacher.prefer(10.0, 12.01, scale, rng) is Preference.SECOND
    assert teacher.prefer(12.01, 10.0, scale, rng) is Preference.FIRST


def test_near_ties_are_equal_never_first_whatever_the_teacher() -> None:
    """Indifference must come back as EQUAL (the authors' code answered "first is better")."""
    for config in ({}, {"rationality": 0.5}, {"mistake_prob": 1.0}, {"rationality": 2.0, "mistake_prob": 0.3}):
        teacher = _teacher(**config)
        rng = teacher.rng("ties")
        answers = {teacher.prefer(5.0, 5.0 + d, 1.0, rng) for d in np.linspace(-0.099, 0.099, 41)}
        assert answers == {Preference.EQUAL}, config


def test_an_exact_tie_is_equal_even_without_an_equal_band() -> None:
    teacher = _teacher(equal_fraction=0.0)
    rng = teacher.rng("tie")
    assert teacher.prefer(3.0, 3.0, 1.0, rng) is Preference.EQUAL
    assert _teacher().prefer(3.0, 3.0, 0.0, rng) is Preference.EQUAL  # all values alike: std 0


def test_a_perfectly_rational_teacher_prefers_the_higher_value() -> None:
    teacher = _teacher()
    rng = teacher.rng("rational")
    assert teacher.prefer(3.0, 1.0, 1.0, rng) is Preference.FIRST
    assert teacher.prefer(1.0, 3.0, 1.0, rng) is Preference.SECOND


def test_boltzmann_rationality_mixes_near_ties_and_gets_big_gaps_right() -> None:
    teacher = _teacher(rationality=1.0, seed=7)
    rng = teacher.rng("boltzmann")
    near = Counter(teacher.prefer(1.3, 1.0, 1.0, rng) for _ in range(2000))  # P(first) = sigmoid(0.3) = 0.574
    assert near[Preference.FIRST] + near[Preference.SECOND] == 2000
    assert near[Preference.FIRST] / 2000 == pytest.approx(1 / (1 + np.exp(-0.3)), abs=0.04)
    far = Counter(teacher.prefer(1.0, 31.0, 1.0, rng) for _ in range(500))  # P(first) = sigmoid(-30)
    assert far == {Preference.SECOND: 500}


def test_boltzmann_choices_get_more_rational_with_rationality() -> None:
    def agreement(rationality: float) -> float:
        teacher = _teacher(rationality=rationality, seed=8)
        rng = teacher.rng("r")
        return float(np.mean([teacher.prefer(1.5, 1.0, 1.0, rng) is Preference.FIRST for _ in range(3000)]))

    assert agreement(0.5) < agreement(2.0) < agreement(10.0)


def test_mistake_prob_one_flips_every_preference() -> None:
    teacher = _teacher(mistake_prob=1.0)
    rng = teacher.rng("mistakes")
    assert {teacher.prefer(10.0, 1.0, 1.0, rng) for _ in range(50)} == {Preference.SECOND}
    assert {teacher.prefer(1.0, 10.0, 1.0, rng) for _ in range(50)} == {Preference.FIRST}


def test_mistakes_happen_at_their_rate() -> None:
    teacher = _teacher(mistake_prob=0.25, seed=9)
    rng = teacher.rng("rate")
    flipped = np.mean([teacher.prefer(10.0, 1.0, 1.0, rng) is Preference.SECOND for _ in range(4000)])
    assert flipped == pytest.approx(0.25, abs=0.03)


def test_mistake_prob_one_gives_random_ratings() -> None:
    teacher = _teacher(mistake_prob=1.0, seed=10)
    rng = teacher.rng("random-ratings")
    ratings = Counter(teacher.rating(10, rng) for _ in range(2000))
    assert set(ratings) == set(range(1, 11))
    assert ratings[10] < 400  # uniform: about 200, not the true 10


# --- segment values: discount and myopia -------------------------------------------------------


def test_segment_value_is_the_discounted_return_without_myopia() -> None:
    teacher = Teacher(TeacherConfig(), gamma=0.9)
    assert teacher.segment_value(np.array([1.0, 2.0, 3.0])) == pytest.approx(1.0 + 0.9 * 2.0 + 0.81 * 3.0)


def test_myopia_weights_later_steps_more() -> None:
    teacher = Teacher(TeacherConfig(myopia=0.5), gamma=1.0)
    early, late = np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0])
    assert teacher.segment_value(early) == pytest.approx(0.125)
    assert teacher.segment_value(late) == pytest.approx(1.0)
    weights = [teacher.segment_value(np.eye(4)[t]) for t in range(4)]
    assert weights == sorted(weights) and len(set(weights)) == 4
    # A non-myopic teacher with gamma = 1 weighs them alike.
    assert Teacher(TeacherConfig(), gamma=1.0).segment_value(early) == Teacher(
        TeacherConfig(), gamma=1.0
    ).segment_value(late)


# --- skipping ----------------------------------------------------------------------------------


def test_skip_threshold_is_the_quantile_of_the_values() -> None:
    values = np.arange(101.0)
    assert _teacher().skip_threshold(values) is None
    teacher = _teacher(skip_quantile=0.3)
    threshold = teacher.skip_threshold(values)
    assert threshold == pytest.approx(30.0)
    assert teacher.skip(29.9, threshold) and not teacher.skip(30.0, threshold)
    assert not teacher.skip(-1e9, None)
    assert teacher.skip_threshold(np.array([])) is None


# --- determinism -------------------------------------------------------------------------------


def _draws(seed: int, query_id: str) -> np.ndarray:
    teacher = _teacher(beta=0.3, seed=seed)
    return teacher.perturb(np.full(50, 5.0), 0.0, 10.0, teacher.rng(query_id))


def test_same_seed_and_query_id_give_the_same_draws() -> None:
    assert np.array_equal(_draws(3, "query-1"), _draws(3, "query-1"))
    teacher = _teacher(seed=3)
    assert np.array_equal(teacher.rng("a").random(10), teacher.rng("a").random(10))


def test_other_query_ids_or_seeds_give_other_draws() -> None:
    reference = _draws(3, "query-1")
    assert not np.array_equal(reference, _draws(3, "query-2"))
    assert not np.array_equal(reference, _draws(4, "query-1"))
    assert not np.array_equal(_draws(3, "query-10"), _draws(3, "query-1"))


def test_draws_do_not_depend_on_other_queries() -> None:
    teacher = _teacher(beta=0.3, seed=3)
    first = teacher.rng("x").random(5)
    for other in ("a", "b", "c"):
        teacher.rng(other).random(100)
    assert np.array_equal(teacher.rng("x").random(5), first)


# --- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("beta", -0.1),
        ("beta", float("nan")),
        ("beta", float("inf")),
        ("equal_fraction", -0.01),
        ("equal_fraction", 1.0),
        ("rationality", 0.0),
        ("rationality", -1.0),
        ("myopia", 0.0),
        ("myopia", 1.01),
        ("mistake_prob", -0.1),
        ("mistake_prob", 1.1),
        ("skip_quantile", -0.1),
        ("skip_quantile", 1.0),
        ("tie_window", -1),
    ],
)
def test_invalid_configs_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        TeacherConfig(**{field: value})


def test_boundary_configs_are_accepted() -> None:
    config = TeacherConfig(beta=0.0, equal_fraction=0.0, rationality=1e-3, myopia=1.0, mistake_prob=1.0)
    assert config.mistake_prob == 1.0
    TeacherConfig(equal_fraction=0.99, myopia=1e-3, mistake_prob=0.0, skip_quantile=0.99)


def test_a_correction_must_beat_the_original_by_the_equal_margin_not_by_float_noise() -> None:
    """Issue 19, point 4: corrections of the oracle's own behaviour came back "better" by 2.2e-5."""
    teacher = Teacher(TeacherConfig(), gamma=0.99)
    std = 90.0
    assert not teacher.improves(250.000022, 250.0, std)  # a tie in floating point
    assert not teacher.improves(258.0, 250.0, std)  # within 10 % of the std: a comparison says equal
    assert teacher.improves(260.0, 250.0, std)
    assert not teacher.improves(240.0, 250.0, std)
    assert Teacher(TeacherConfig(equal_fraction=0.0), gamma=0.99).improves(250.000022, 250.0, std)


# --- the scale of "equal" that follows the segments compared -------------------------------------


def test_compared_values_scale_is_the_std_of_the_window_and_the_query_clipped_to_the_range() -> None:
    compared = ComparedValues(window=4)
    assert compared.scale([5.0], 0.0, 100.0) == 0.0  # one value: no spread yet
    assert compared.scale([1.0, 3.0], 0.0, 100.0) == pytest.approx(1.0)  # the query's own values
    compared.add([1.0, 3.0, float("nan")])  # a non-finite value is never held
    assert compared.values().tolist() == [1.0, 3.0]
    assert compared.scale([5.0, 7.0], 0.0, 100.0) == pytest.approx(np.std([1.0, 3.0, 5.0, 7.0]))
    compared.add([5.0, 7.0, 9.0])  # the window keeps its last 4
    assert compared.values().tolist() == [3.0, 5.0, 7.0, 9.0]
    # the newest 4 of window and query together; an extreme value counts at the range's edge only
    assert compared.scale([1e9], 0.0, 10.0) == pytest.approx(np.std([5.0, 7.0, 9.0, 10.0]))


def test_compared_values_restore_refuses_what_it_cannot_have_saved() -> None:
    compared = ComparedValues(window=3)
    compared.restore(np.array([1.0, 2.0, 3.0, 4.0]), largest=10.0)
    assert compared.values().tolist() == [2.0, 3.0, 4.0]
    for bad in (np.array([np.inf]), np.array([11.0])):
        with pytest.raises(ValueError, match="finite and within"):
            compared.restore(bad, largest=10.0)
    assert compared.values().tolist() == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="at least 1"):
        ComparedValues(window=0)
