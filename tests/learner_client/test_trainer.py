"""The reward trainer: it learns a known reward from ratings and comparisons, trains each type
with its own optimiser, keeps the best validation weights, and survives malformed replies."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import torch

from learner_client.config import REWARD_SHIFT
from learner_client.reward.joint import Combination, JointReward
from learner_client.reward.labels import PairSet
from learner_client.reward.losses import regression_loss, set_values
from learner_client.reward.model import FeatureEncoder, RewardNetConfig
from learner_client.reward.trainer import RewardTrainer, TrainerConfig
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
    FeedbackType,
    Preference,
    Query,
    RatingQuery,
    RatingReply,
    Reply,
    Segment,
    SimState,
)
from protocol.kinds import AGENT_SEGMENT_TYPES

ENV = "Hopper-v5"
OBS_DIM, ACT_DIM, STEPS = 11, 3, 10
NET = RewardNetConfig(hidden=(32, 32))
TRUE_WEIGHTS = np.random.default_rng(42).normal(size=OBS_DIM)
START = SimState(Backend.MUJOCO, 3, physics=np.zeros(OBS_DIM + 2))


def true_reward(observations: np.ndarray) -> np.ndarray:
    """The reward the answers follow: linear in the observation, blind to the action."""
    return observations @ TRUE_WEIGHTS


def synthetic_segments(n: int, seed: int, steps: int = STEPS, obs_dim: int = OBS_DIM) -> list[Segment]:
    """Hopper-sized segments whose observations wander around a per-segment centre, so returns differ."""
    rng = np.random.default_rng(seed)
    segments = []
    for _ in range(n):
        centre = rng.normal(size=obs_dim)
        observations = centre + 0.5 * rng.normal(size=(steps, obs_dim))
        actions = rng.uniform(-1, 1, size=(steps, ACT_DIM)).astype(np.float32)
        segments.append(Segment(observations, actions, START))
    return segments


def rating_of(segment: Segment) -> int:
    """1-10 from the mean true reward (equal-width bins over about +-2.5 std of segment means)."""
    spread = 2.5 * np.linalg.norm(TRUE_WEIGHTS)
    mean = float(true_reward(segment.observations).mean())
    return int(np.clip(1 + np.floor(10 * (mean + spread) / (2 * spread)), 1, 10))


def preference_of(first: Segment, second: Segment) -> Preference:
    difference = true_reward(first.observations).sum() - true_reward(second.observations).sum()
    if abs(difference) < 0.5:
        return Preference.EQUAL
    return Preference.FIRST if difference > 0 else Preference.SECOND


def answered_ratings(segments: list[Segment], prefix: str) -> list[tuple[Query, Reply]]:
    answered: list[tuple[Query, Reply]] = []
    for i in range(0, len(segments), 8):
        chunk = tuple(segments[i : i + 8])
        query_id = f"{prefix}-{i}"
        answered.append(
            (RatingQuery(query_id, ENV, chunk), RatingReply(query_id, "a1", tuple(rating_of(s) for s in chunk)))
        )
    return answered


def answered_comparisons(
    segments: list[Segment], prefix: str, prefer: Callable[[Segment, Segment], Preference] | None = None
) -> list[tuple[Query, Reply]]:
    """Consecutive segments paired, 8 pairs a query, answered by ``prefer`` (``preference_of`` by default)."""
    prefer = preference_of if prefer is None else prefer
    pairs = list(zip(segments[0::2], segments[1::2], strict=True))
    answered: list[tuple[Query, Reply]] = []
    for i in range(0, len(pairs), 8):
        chunk = tuple(pairs[i : i + 8])
        query_id = f"{prefix}-{i}"
        preferences = tuple(prefer(a, b) for a, b in chunk)
        answered.append((ComparisonQuery(query_id, ENV, chunk), ComparisonReply(query_id, "a1", preferences)))
    return answered


def reference_pairs(segments: list[Segment]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate([s.observations for s in segments]), np.concatenate([s.actions for s in segments])


def make_trainer(
    types: tuple[FeedbackType, ...], joint_reward: JointReward | None = None, **config: Any
) -> RewardTrainer:
    reference = reference_pairs(synthetic_segments(20, seed=100))
    return RewardTrainer(
        types,
        FeatureEncoder((OBS_DIM,), ACT_DIM, None),
        NET,
        joint_reward if joint_reward is not None else JointReward(),
        max_pairs=STEPS,
        reference=lambda: reference,
        random_rollout=None,
        config=TrainerConfig(**config),
    )


def parameters_of(trainer: RewardTrainer, feedback_type: FeedbackType) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in trainer.models[feedback_type].state_dict().items()}


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """As the trainer's own thread runs (it sets one): these tiny matmuls only contend with more."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# --- learning a known reward -----------------------------------------------------------------


def test_ratings_and_comparisons_teach_a_reward_that_correlates_with_the_true_one() -> None:
    joint = JointReward(Combination.INVERSE_VARIANCE)
    trainer = make_trainer((FeedbackType.RATING, FeedbackType.COMPARISON), joint, round_seconds=2.0)
    answered = answered_ratings(synthetic_segments(160, seed=1), "r") + answered_comparisons(
        synthetic_segments(320, seed=2), "c"
    )
    for query, reply in answered:
        trainer.add(query, reply)
    assert trainer.counts() == {FeedbackType.RATING: 160, FeedbackType.COMPARISON: 160}
    assert trainer.rejected == 0 and trainer.has_new_data()
    for _ in range(6):  # warm-started rounds of 50 epochs per type: about 0.3 s each on one core
        stats = trainer.train_round()
    assert not trainer.has_new_data() and trainer.version == 6 and len(trainer.rounds) == 6
    assert set(stats.validation_loss) == {FeedbackType.RATING, FeedbackType.COMPARISON}
    snapshot = joint.snapshot
    assert snapshot is not None and snapshot.version == 6
    assert snapshot.trained == (FeedbackType.RATING, FeedbackType.COMPARISON)
    # held-out pairs, never asked about
    observations, actions = reference_pairs(synthetic_segments(60, seed=3))
    truth = true_reward(observations)
    per_type = snapshot.predict(observations, actions).mean(axis=1)
    for row, feedback_type in enumerate(snapshot.trained):
        correlation = np.corrcoef(per_type[row], truth)[0, 1]
        assert correlation > 0.8, f"{feedback_type.value}: {correlation:.3f}"
    assert np.corrcoef(joint(observations, actions, update=False), truth)[0, 1] > 0.8


# --- one optimiser per type ------------------------------------------------------------------


def test_each_type_has_its_own_optimiser_over_its_own_weights() -> None:
    trainer = make_trainer((FeedbackType.RATING, FeedbackType.COMPARISON, FeedbackType.DESCRIPTION))
    owners: dict[int, FeedbackType] = {}
    for feedback_type, optimizer in trainer.optimizers.items():
        optimised = {id(p) for group in optimizer.param_groups for p in group["params"]}
        assert optimised == {id(p) for p in trainer.models[feedback_type].parameters()}
        for parameter_id in optimised:
            assert owners.setdefault(parameter_id, feedback_type) is feedback_type
    assert len({id(o) for o in trainer.optimizers.values()}) == 3


def test_training_one_type_leaves_the_other_types_weights_unchanged() -> None:
    trainer = make_trainer((FeedbackType.RATING, FeedbackType.COMPARISON), round_seconds=0.5, max_epochs=5)
    rating, comparison = FeedbackType.RATING, FeedbackType.COMPARISON
    rating_before, comparison_before = parameters_of(trainer, rating), parameters_of(trainer, comparison)
    for query, reply in answered_comparisons(synthetic_segments(40, seed=4), "c"):
        trainer.add(query, reply)
    trainer.train_round()
    rating_after, comparison_after = parameters_of(trainer, rating), parameters_of(trainer, comparison)
    assert all(torch.equal(rating_before[k], rating_after[k]) for k in rating_before)
    assert not all(torch.equal(comparison_before[k], comparison_after[k]) for k in comparison_before)
    assert trainer.optimizers[FeedbackType.RATING].state == {}, "the untrained type's optimiser never stepped"
    assert trainer.joint_reward.snapshot is not None
    assert trainer.joint_reward.snapshot.trained == (FeedbackType.COMPARISON,)
    # once ratings arrive both are trained, and the published stack follows the run's type order
    for query, reply in answered_ratings(synthetic_segments(16, seed=5), "r"):
        trainer.add(query, reply)
    trainer.train_round()
    assert trainer.joint_reward.snapshot.trained == (FeedbackType.RATING, FeedbackType.COMPARISON)
    assert trainer.joint_reward.version == trainer.version == 2


# --- early stopping --------------------------------------------------------------------------


def _validation_loss(trainer: RewardTrainer, feedback_type: FeedbackType) -> float:
    """The held-out items' loss (every 5th item; through every mask, averaged), computed here."""
    arrays = trainer.datasets[feedback_type].arrays()
    held_out = np.arange(len(arrays["y"])) % trainer.config.validation_every == trainer.config.validation_every - 1
    model = trainer.models[feedback_type]
    x = (torch.from_numpy(arrays["x1"][held_out]) - torch.from_numpy(trainer.encoder.mean)) / torch.from_numpy(
        trainer.encoder.std
    )
    weights = torch.from_numpy(arrays["w1"][held_out])
    with torch.no_grad():
        rewards = model(x.reshape(1, -1, x.shape[-1]).expand(model.n_masks, -1, -1))
        values = set_values(rewards.reshape(model.n_masks, *weights.shape), weights).mean(dim=0)
        return float(regression_loss(values, torch.from_numpy(arrays["y"][held_out])))


def test_early_stopping_restores_the_best_validation_weights() -> None:
    """Ratings that are noise: the held-out loss soon rises, training stops, the best weights stay."""
    trainer = make_trainer(
        (FeedbackType.RATING,), learning_rate=1e-2, weight_decay=0.0, patience=3, max_epochs=300, round_seconds=60.0
    )
    rng = np.random.default_rng(6)
    segments = synthetic_segments(40, seed=6)
    for i in range(0, 40, 8):
        ratings = tuple(int(r) for r in rng.integers(1, 11, size=8))
        trainer.add(RatingQuery(f"n-{i}", ENV, tuple(segments[i : i + 8])), RatingReply(f"n-{i}", "a1", ratings))
    stats = trainer.train_round()
    rating = FeedbackType.RATING
    assert stats.epochs[rating] < 300, "the held-out loss never rose: no early stop to test"
    best = stats.validation_loss[rating]
    assert _validation_loss(trainer, rating) == pytest.approx(best, rel=1e-5, abs=1e-7)
    # the weights were restored to an earlier epoch: the published snapshot scores with them too
    snapshot = trainer.joint_reward.snapshot
    assert snapshot is not None
    observations, actions = reference_pairs(segments[:2])
    features = torch.from_numpy(trainer.encoder(observations, actions))
    with torch.no_grad():
        own = trainer.models[rating](features.expand(NET.n_masks, -1, -1)).numpy()
    assert np.allclose(snapshot.predict(observations, actions)[0], own, atol=1e-5)


def test_few_items_train_without_a_holdout() -> None:
    trainer = make_trainer((FeedbackType.RATING,), max_epochs=4, round_seconds=5.0)
    for query, reply in answered_ratings(synthetic_segments(8, seed=7), "r"):  # < 2 x validation_every items
        trainer.add(query, reply)
    stats = trainer.train_round()
    assert stats.epochs[FeedbackType.RATING] == 4 and FeedbackType.RATING not in stats.validation_loss
    assert np.isfinite(stats.train_loss[FeedbackType.RATING])


# --- what is published, and when ------------------------------------------------------------


def test_a_round_without_data_publishes_nothing() -> None:
    trainer = make_trainer((FeedbackType.RATING,))
    assert not trainer.has_new_data()
    stats = trainer.train_round()
    assert stats.epochs == {} and stats.version == trainer.version == 0 and trainer.rounds == []
    assert trainer.joint_reward.snapshot is None and trainer.joint_reward.version == 0


def test_publication_starts_the_standardisation_on_the_reference_pairs() -> None:
    published: list[int] = []
    trainer = make_trainer((FeedbackType.RATING,), max_epochs=3)
    trainer.after_publish.append(lambda: published.append(trainer.joint_reward.version))
    for query, reply in answered_ratings(synthetic_segments(16, seed=8), "r"):
        trainer.add(query, reply)
    trainer.train_round()
    assert published == [1]
    observations, actions = trainer.reference()
    z, _ = trainer.joint_reward.standardised(observations, actions, update=False)
    assert abs(z.mean()) < 1e-3 and z.std() == pytest.approx(1.0, abs=1e-3)
    # the encoder was fitted on the data and frozen into the snapshot
    assert trainer.joint_reward.snapshot is not None
    assert np.array_equal(trainer.joint_reward.snapshot.encoder.mean, trainer.encoder.mean)
    assert trainer.joint_reward.snapshot.encoder is not trainer.encoder
    assert not np.allclose(trainer.encoder.std, 1.0)


# --- the learnt survival shift ---------------------------------------------------------------

ALIVE = 3.0
"""What each step alive pays under the answers' reward (Hopper's healthy bonus, here ~0.8 of a step's std)."""


def cut_short(segments: list[Segment], seed: int) -> list[Segment]:
    """Half the segments end early, as an episode's last segment does when the agent falls."""
    rng = np.random.default_rng(seed)
    out = []
    for segment in segments:
        steps = int(rng.integers(2, STEPS)) if rng.random() < 0.5 else STEPS
        out.append(Segment(segment.observations[:steps], segment.actions[:steps], START))
    return out


def alive_preference(first: Segment, second: Segment) -> Preference:
    values = [float((true_reward(s.observations) + ALIVE).sum()) for s in (first, second)]
    if abs(values[0] - values[1]) < 0.5:
        return Preference.EQUAL
    return Preference.FIRST if values[0] > values[1] else Preference.SECOND


def comparisons_cut_short() -> list[tuple[Query, Reply]]:
    """240 pairs, half of their segments cut short, each step alive paying ``ALIVE`` (``alive_preference``)."""
    return answered_comparisons(cut_short(synthetic_segments(480, seed=21), seed=22), "c", alive_preference)


def test_a_learnt_shift_prices_a_step_alive_as_the_answers_about_segments_cut_short_do() -> None:
    """Comparisons that prefer the longer of two segments (each step alive pays ``ALIVE``) teach the level:
    published with the snapshot, it is the intercept of the true reward regressed on the joint reward."""
    joint = JointReward(shift=0.0, learn_shift=True, clip=False)
    trainer = make_trainer((FeedbackType.COMPARISON,), joint, round_seconds=2.0)
    trainer.terminations_seen = True
    for query, reply in comparisons_cut_short():
        trainer.add(query, reply)
    assert joint.current_shift == 0.0  # nothing learnt yet: no shift assumed
    for _ in range(4):
        trainer.train_round()
    snapshot = joint.snapshot
    assert snapshot is not None and trainer.level is not None and snapshot.level == trainer.level.level
    assert set(trainer.level.sources) == {"comparison"}
    observations, actions = trainer.reference()
    unshifted = JointReward(shift=0.0)
    unshifted.publish_with_stats(snapshot, *_stats_of(joint))
    paid = unshifted(observations, actions, update=False)
    slope, intercept = np.polyfit(paid, true_reward(observations) + ALIVE, 1)
    assert slope > 0 and snapshot.level is not None
    assert abs(snapshot.level - intercept / slope) < 0.3 * abs(intercept / slope), (snapshot.level, intercept / slope)
    np.testing.assert_allclose(joint(observations, actions, update=False), paid + snapshot.level, atol=1e-5)
    # The agent stops falling: its latest comparisons are all of full length, and the level still comes from the
    # latest pairs of unequal lengths, scored by the new models.
    for query, reply in answered_comparisons(synthetic_segments(2 * 160, seed=24), "full"):
        trainer.add(query, reply)
    trainer.train_round()
    assert trainer.level.level is not None and joint.version == snapshot.version + 1
    assert joint.snapshot is not None and joint.snapshot.level == trainer.level.level
    assert abs(trainer.level.level - snapshot.level) < 0.3 * abs(snapshot.level)


def test_a_learnt_shift_waits_for_an_episode_ended_by_termination() -> None:
    """Where no episode has been seen to end by termination, a constant on every step changes no policy: nothing is
    fitted and the fixed shift is paid, until the feedback process reports a fall; ``shift_after_termination`` off
    fits at once."""
    pairs = comparisons_cut_short()
    waiting, at_once = JointReward(learn_shift=True, clip=False), JointReward(shift=0.0, learn_shift=True, clip=False)
    trainers = (make_trainer((FeedbackType.COMPARISON,), waiting, round_seconds=1.0),
                make_trainer((FeedbackType.COMPARISON,), at_once, round_seconds=1.0,
                             shift_after_termination=False))  # fmt: skip
    for trainer in trainers:
        for query, reply in pairs:
            trainer.add(query, reply)
        for _ in range(3):
            trainer.train_round()
    assert trainers[0].level is None and waiting.snapshot is not None and waiting.snapshot.level is None
    assert waiting.current_shift == REWARD_SHIFT  # the fixed shift meanwhile: a constant where nothing ends early
    assert trainers[1].level is not None and at_once.snapshot is not None and at_once.snapshot.level is not None
    trainers[0].terminations_seen = True
    trainers[0].train_round()
    assert trainers[0].level is not None and waiting.snapshot.level is not None
    assert waiting.current_shift == waiting.snapshot.level


def alive_rating(segment: Segment, low: float = -60.0, high: float = 140.0) -> int:
    """1-10 from the segment's value, each step alive paying ``ALIVE`` (equal bins over ``low``-``high``)."""
    value = float((true_reward(segment.observations) + ALIVE).sum())
    return int(np.clip(1 + np.floor(10 * (value - low) / (high - low)), 1, 10))


def test_a_learnt_shift_stays_when_the_latest_items_no_longer_identify_it() -> None:
    """Ratings identify the level while segments are cut short; once the latest ratings are all of full length
    none is found, and the snapshot keeps the last one (going back to none would teach the agent to fall again)."""
    joint = JointReward(shift=0.0, learn_shift=True, clip=False)
    trainer = make_trainer((FeedbackType.RATING,), joint, round_seconds=2.0)
    trainer.terminations_seen = True

    def rate(segments: list[Segment], prefix: str) -> None:
        for i in range(0, len(segments), 8):
            chunk = tuple(segments[i : i + 8])
            ratings = tuple(alive_rating(s) for s in chunk)
            trainer.add(RatingQuery(f"{prefix}-{i}", ENV, chunk), RatingReply(f"{prefix}-{i}", "a1", ratings))

    rate(cut_short(synthetic_segments(160, seed=31), seed=32), "cut")
    for _ in range(3):
        trainer.train_round()
    assert trainer.level is not None and trainer.level.level is not None
    identified = trainer.level.level
    assert joint.snapshot is not None and joint.snapshot.level == identified
    rate(synthetic_segments(160, seed=33), "full")
    trainer.train_round()
    assert trainer.level.level is None and set(trainer.level.sources) == set()
    assert joint.snapshot is not None and joint.snapshot.version == 4 and joint.snapshot.level == identified
    fixed = make_trainer((FeedbackType.COMPARISON,), JointReward(), max_epochs=2)
    fixed.add(*next(iter(answered_comparisons(synthetic_segments(16, seed=23), "f"))))
    fixed.train_round()
    assert fixed.level is None and fixed.joint_reward.snapshot is not None
    assert fixed.joint_reward.snapshot.level is None and fixed.joint_reward.current_shift == REWARD_SHIFT


def _stats_of(joint: JointReward) -> tuple[np.ndarray, np.ndarray, float]:
    stats = joint.stats()
    assert stats is not None
    return stats.mean.copy(), stats.var.copy(), float(stats.count)


# --- malformed replies -----------------------------------------------------------------------


def test_malformed_replies_are_counted_and_leave_the_datasets_unchanged() -> None:
    trainer = make_trainer((FeedbackType.RATING, FeedbackType.COMPARISON, FeedbackType.DEMONSTRATION))
    good = synthetic_segments(4, seed=9)
    too_long = synthetic_segments(1, seed=10, steps=STEPS + 5)[0]
    wrong_obs = synthetic_segments(1, seed=11, obs_dim=OBS_DIM - 4)[0]
    malformed: list[tuple[Query, Reply]] = [
        (RatingQuery("m-1", ENV, (good[0], good[1])), RatingReply("m-1", "a1", (5,))),  # too few items
        (RatingQuery("m-2", ENV, (good[0],)), ComparisonReply("m-2", "a1", (Preference.FIRST,))),  # another type
        (RatingQuery("m-3", ENV, (good[0],)), RatingReply("m-4", "a1", (5,))),  # another query
        (RatingQuery("m-5", ENV, (good[0], wrong_obs)), RatingReply("m-5", "a1", (3, 4))),  # observations of 7
        (
            ComparisonQuery("m-6", ENV, ((good[0], good[1]), (good[2], too_long))),  # longer than max_pairs
            ComparisonReply("m-6", "a1", (Preference.FIRST, Preference.SECOND)),
        ),
        (  # no random rollout to compare a demonstration with
            DemonstrationQuery("m-7", ENV, (START,), horizon=STEPS),
            DemonstrationReply("m-7", "a1", (good[3],)),
        ),
    ]
    for query, reply in malformed:
        assert trainer.add(query, reply) == 0
    trainer.inbox.put(malformed[0])
    assert trainer.ingest() == 0
    assert trainer.rejected == len(malformed) + 1
    assert all(n == 0 for n in trainer.counts().values()) and not trainer.has_new_data()
    assert all(d.unlabelled == 0 for d in trainer.datasets.values())
    # a type this run does not learn is ignored, not rejected
    assert trainer.add(DescriptionQuery("m-8", ENV, (good[0],)), DescriptionReply("m-8", "a1", (None,))) == 0
    assert trainer.rejected == len(malformed) + 1
    # good replies still go in, aligned, and train
    query = ComparisonQuery("g-1", ENV, ((good[0], good[1]), (good[2], good[3])))
    trainer.inbox.put((query, ComparisonReply("g-1", "a1", (Preference.SECOND, None))))
    assert trainer.ingest() == 1
    arrays = trainer.datasets[FeedbackType.COMPARISON].arrays()
    expected = PairSet(trainer.encoder.raw(good[1].observations, good[1].actions), np.ones(STEPS))
    assert np.array_equal(arrays["x2"][0], expected.features) and np.array_equal(arrays["y"], [0.0])
    assert trainer.train_round().epochs[FeedbackType.COMPARISON] >= 1


def test_yields_count_training_items_per_answered_item_of_each_type() -> None:
    """H9: a description's one item trains one item per cluster its segment covers; a skipped item
    trains none; a type not answered yet has no yield."""
    types = (FeedbackType.RATING, FeedbackType.DESCRIPTION, FeedbackType.CORRECTION)
    trainer = make_trainer(types)
    segments = synthetic_segments(8, seed=12)
    assert trainer.yields() == {}
    for query, reply in answered_ratings(segments, "r"):
        trainer.add(query, reply)
    clusters = tuple(ClusterDescription(c, np.full(OBS_DIM, float(c)), np.zeros(ACT_DIM), 0.1 * c, 5) for c in range(3))
    description = Description.from_clusters(np.array([0, 0, 1, 1, 1, 2, 2, 2, 2, 2]), clusters)
    query = DescriptionQuery("d", ENV, (segments[0], segments[1]))
    assert trainer.add(query, DescriptionReply("d", "a1", (description, None))) == 3
    assert trainer.yields() == {FeedbackType.RATING: 1.0, FeedbackType.DESCRIPTION: 1.5}
    assert trainer.answered == {FeedbackType.RATING: 8, FeedbackType.DESCRIPTION: 2, FeedbackType.CORRECTION: 0}
    # a rejected reply is not counted as answered
    assert trainer.add(query, DescriptionReply("other", "a1", (description, None))) == 0
    assert trainer.answered[FeedbackType.DESCRIPTION] == 2


# --- validation gates: a confidently wrong type gets no say ---------------------------------------


def inverted_ratings(segments: list[Segment], prefix: str) -> list[tuple[Query, Reply]]:
    """Ratings of the opposite reward: a type whose model will be confidently wrong."""
    answered: list[tuple[Query, Reply]] = []
    for query, reply in answered_ratings(segments, prefix):
        assert isinstance(reply, RatingReply)
        flipped = tuple(None if r is None else 11 - r for r in reply.ratings)
        answered.append((query, RatingReply(reply.query_id, reply.answerer, flipped)))
    return answered


def answered_corrections(segments: list[Segment], prefix: str) -> list[tuple[Query, Reply]]:
    """Each segment "corrected" by the better (by the true reward) of itself and its neighbour."""
    answered: list[tuple[Query, Reply]] = []
    for i in range(0, len(segments) - 8, 8):
        chunk = tuple(segments[i : i + 8])
        better = tuple(
            Correction(n if true_reward(n.observations).sum() > true_reward(s.observations).sum() else None)
            for s, n in zip(chunk, segments[i + 1 : i + 9], strict=True)
        )
        query_id = f"{prefix}-{i}"
        answered.append((CorrectionQuery(query_id, ENV, chunk), CorrectionReply(query_id, "a1", better)))
    return answered


def test_a_type_trained_on_wrong_answers_is_gated_out_and_the_joint_reward_stays_right() -> None:
    joint = JointReward(Combination.INVERSE_VARIANCE)
    types = (FeedbackType.RATING, FeedbackType.COMPARISON, FeedbackType.CORRECTION)
    trainer = make_trainer(types, joint, round_seconds=3.0, gate_types=tuple(FeedbackType))
    answered = (
        inverted_ratings(synthetic_segments(160, seed=1), "r")
        + answered_comparisons(synthetic_segments(320, seed=2), "c")
        + answered_corrections(synthetic_segments(330, seed=3), "x")
    )
    for query, reply in answered:
        trainer.add(query, reply)
    stats = trainer.train_round()
    # every model is tested on the others' items (and its own held-out ones): the ratings contradict
    # both other types, which agree with each other
    quality = {t: q for t, q in stats.quality.items() if q is not None}
    assert set(quality) == set(types)
    assert quality[FeedbackType.RATING] < 0 < min(quality[FeedbackType.COMPARISON], quality[FeedbackType.CORRECTION])
    snapshot = joint.snapshot
    assert snapshot is not None and snapshot.gates is not None
    gates = dict(zip(snapshot.trained, snapshot.gates, strict=True))
    assert gates[FeedbackType.RATING] == 0.0 and gates[FeedbackType.COMPARISON] > 0

    observations, actions = reference_pairs(synthetic_segments(40, seed=7))
    truth = true_reward(observations)
    gated = joint(observations, actions, update=False)
    joint.gated = False
    ungated = joint(observations, actions, update=False)
    assert np.corrcoef(gated, truth)[0, 1] > np.corrcoef(ungated, truth)[0, 1]
    assert np.corrcoef(gated, truth)[0, 1] > 0.5


def corrections_for_the_worse(segments: list[Segment], prefix: str) -> list[tuple[Query, Reply]]:
    """Each segment "corrected" by a copy of itself moved against the true reward: the items of a
    correction model that ranks the agent's segments backwards, which still orders them as it learnt."""
    worse = TRUE_WEIGHTS / np.linalg.norm(TRUE_WEIGHTS)
    answered: list[tuple[Query, Reply]] = []
    for i in range(0, len(segments), 8):
        chunk = tuple(segments[i : i + 8])
        moved = tuple(Correction(Segment(s.observations - worse, s.actions, s.start)) for s in chunk)
        answered.append((CorrectionQuery(f"{prefix}-{i}", ENV, chunk), CorrectionReply(f"{prefix}-{i}", "a1", moved)))
    return answered


def test_gates_on_the_items_about_the_agents_own_segments_expose_a_model_its_own_items_pass() -> None:
    """A correction's items set other behaviour against the agent's: judged by its own items a model
    trained on them looks right; the comparisons of the agent's segments expose it."""
    types = (FeedbackType.COMPARISON, FeedbackType.CORRECTION)
    answered = answered_comparisons(synthetic_segments(320, seed=2), "c") + corrections_for_the_worse(
        synthetic_segments(320, seed=3), "x"
    )
    quality = {}
    for label, gate_types in (("agent", AGENT_SEGMENT_TYPES), ("every type", tuple(FeedbackType))):
        trainer = make_trainer(types, round_seconds=3.0, gate_types=gate_types)
        for query, reply in answered:
            trainer.add(query, reply)
        quality[label] = trainer.train_round().quality[FeedbackType.CORRECTION]
    assert quality["agent"] is not None and quality["agent"] < -0.2  # measured -0.42 to -0.52
    assert quality["every type"] is not None and quality["every type"] > quality["agent"] + 0.5  # 0.28-0.34


def test_a_run_asking_none_of_the_gate_types_measures_the_gates_on_every_types_items() -> None:
    trainer = make_trainer((FeedbackType.CORRECTION,), round_seconds=2.0, gate_types=AGENT_SEGMENT_TYPES)
    for query, reply in corrections_for_the_worse(synthetic_segments(320, seed=3), "x"):
        trainer.add(query, reply)
    quality = trainer.train_round().quality[FeedbackType.CORRECTION]
    assert quality is not None and quality > 0.5  # judged by its own held-out items, not left untested
