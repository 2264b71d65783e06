"""``oracle-ask``'s words: the segments' true returns, the rating scale, and what each answer means
(the whole command against a running oracle: ``tests/integration/test_learner.py``)."""

from __future__ import annotations

import numpy as np

import protocol as p
from oracle_server.ask import AnswerExplainer, one_query_per_type

EDGES = [float(e) for e in np.linspace(0.0, 100.0, 11)]


def segment(seed: int, steps: int = 5) -> p.Segment:
    rng = np.random.default_rng(seed)
    start = p.SimState(p.Backend.MUJOCO, elapsed_steps=0, physics=rng.normal(size=30))
    return p.Segment(rng.normal(size=(steps, 11)), rng.normal(size=(steps, 3)), start)


def description(steps: int, reward: float) -> p.Description:
    return p.Description(
        assignments=np.zeros(steps, dtype=np.int64), cluster_ids=np.array([0]), mean_observations=np.zeros((1, 11)),
        mean_actions=np.zeros((1, 3)), rewards=np.array([reward]), sizes=np.array([4]),
    )  # fmt: skip


def explainer(played_return: float = 80.0) -> tuple[AnswerExplainer, list[p.Query]]:
    a, b = segment(0), segment(1)
    # gamma 1: the returns are the plain sums, 41.2 and 12.5
    rewards = [np.full(5, 41.2 / 5), np.full(5, 2.5)]
    queries = one_query_per_type("Hopper-v5", [a, b], "t")
    return AnswerExplainer([a, b], rewards, 1.0, EDGES, lambda s: np.full(len(s), played_return / len(s))), queries


def test_the_header_gives_each_segments_return_and_the_rating_scale() -> None:
    header = explainer()[0].header()
    assert (
        header[0]
        == "segment A: 5 steps, true return 41.20; segment B: 5 steps, true return 12.50 (discounted, gamma 1)"
    )
    assert header[1].startswith("rating scale: 1-10, equal bins of the discounted return from 0.00 to 100.0")
    assert "edges 0.00, 10.00, 20.00" in header[1]
    a, b = segment(0), segment(1)
    unknown = AnswerExplainer([a, b], [np.ones(5), np.ones(5)], 0.99, None, lambda s: np.ones(len(s)))
    assert unknown.header()[1] == "rating scale: 1-10 (this answerer publishes no rating bins)"


def test_each_answer_says_what_it_means() -> None:
    ex, (rating, comparison, demonstration, correction, description_query, descriptive) = explainer()
    a = rating.segments[0]  # type: ignore[attr-defined]
    words = ex.explain(rating, p.RatingReply("t", "o", ratings=(5, None)))
    assert words.startswith("A: rating 5 of 10: return 41.20 in bin [40.00, 50.00)")
    assert "B: skipped" in words
    assert "bin 4" not in ex.explain(rating, p.RatingReply("t", "o", ratings=(5, 2)))
    noisy = ex.explain(rating, p.RatingReply("t", "o", ratings=(6, 2)))
    assert "A: rating 6 of 10: return 41.20 in bin [40.00, 50.00) (bin 5: the teacher's noise" in noisy
    assert ex.explain(comparison, p.ComparisonReply("t", "o", preferences=(p.Preference.FIRST,))) == (
        "A vs B: the first is better (true returns 41.20 vs 12.50)"
    )
    assert "equal: neither is clearly better" in ex.explain(
        comparison, p.ComparisonReply("t", "o", preferences=(p.Preference.EQUAL,))
    )
    assert ex.explain(demonstration, p.DemonstrationReply("t", "o", demonstrations=(segment(5),))) == (
        "a demonstration of 5 steps from A's start: return 80.00 (A's own: 41.20)"
    )
    assert ex.explain(correction, p.CorrectionReply("t", "o", corrections=(p.Correction(segment(6)),))) == (
        "A: the expert's return 80.00 beats the segment's 41.20 (a corrected segment of 5 steps from its start)"
    )
    assert ex.explain(correction, p.CorrectionReply("t", "o", corrections=(p.Correction(None),))).startswith(
        "A: none better found"
    )
    worse, worse_queries = explainer(played_return=10.0)
    assert "not above the segment's 41.20" in worse.explain(
        worse_queries[3], p.CorrectionReply("t", "o", corrections=(p.Correction(segment(6)),))
    )
    words = ex.explain(description_query, p.DescriptionReply("t", "o", descriptions=(description(len(a), 0.5),)))
    assert words == (
        "A: its 5 steps fall in 1 clusters; their judged reward, averaged over the steps, is 0.500 per step "
        "(the segment's true mean reward per step: 8.240)"
    )
    judged = p.DescriptivePreference(p.Preference.SECOND, description(5, 0.2), description(5, 0.7))
    assert ex.explain(descriptive, p.DescriptivePreferenceReply("t", "o", preferences=(judged,))) == (
        "A vs B: the second is better (judged region rewards per step 0.20 vs 0.70)"
    )
    sampled = p.DescriptivePreference(p.Preference.SECOND, description(5, 0.2), description(5, 0.7), 0, 0)
    assert ex.explain(descriptive, p.DescriptivePreferenceReply("t", "o", preferences=(sampled,))) == (
        "A vs B: the second is better (judged rewards per step of the sampled clusters 0 and 0: 0.20 vs 0.70)"
    )
    error = p.ErrorReply("t", "o", p.ErrorCode.NO_EXPERT_AVAILABLE, "no experts")
    assert ex.explain(correction, error) == "error no_expert_available: no experts"


def test_returns_past_the_scale_are_rated_at_its_ends() -> None:
    a, b = segment(0), segment(1)
    ex = AnswerExplainer([a, b], [np.full(5, 30.0), np.full(5, -1.0)], 1.0, EDGES, lambda s: np.ones(len(s)))
    query = one_query_per_type("Hopper-v5", [a, b], "t")[0]
    words = ex.explain(query, p.RatingReply("t", "o", ratings=(10, 1)))
    assert "A: rating 10 of 10: return 150.0 above the scale, so bin 10 [90.00, 100.0)" in words
    assert "B: rating 1 of 10: return -5.00 below the scale, so bin 1 [0.00, 10.00)" in words
