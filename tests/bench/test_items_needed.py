"""``bench.learning.items_needed``: a run's own answers replayed into a fresh model of one type, over a real
``FeedbackStore`` (queries, answers and recordings as the learner keeps them): what a model of the first items
says of the segments asked next and of the run's last ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.learning.items_needed import main, measure
from learner_client.feedback.records import FeedbackStore
from learner_client.segments import RecordedSegment
from protocol import Backend, FeedbackType, RatingQuery, RatingReply, Segment, SimState

STEPS, PER_QUERY = 20, 8


def _run(run_dir: Path, queries: int) -> Path:
    """A run whose agent moves along the first observation coordinate from 0 to 5 as it learns, whose true reward
    peaks at 1.5 (``-(x - 1.5)^2`` a step), each segment rated 1-10 from its mean reward: early on, further along
    is better; past the peak, worse, which a model of the early items alone cannot know."""
    run_dir.mkdir()
    rng = np.random.default_rng(0)
    config = {"env_id": "Walker2d-v5", "seed": 0, "segment_length": STEPS, "reward_hidden": [32, 32],
              "reward_round_s": 5.0, "reward_shift": 2.0, "reward_clip": False}  # fmt: skip
    (run_dir / "config.json").write_text(json.dumps(config))
    store = FeedbackStore(run_dir / "feedback.sqlite")
    for q in range(queries):
        recorded = []
        for _ in range(PER_QUERY):
            level = 5.0 * q / queries + 0.5 * rng.normal()
            observations = np.column_stack([level + 0.3 * rng.normal(size=STEPS), rng.normal(size=(STEPS, 2))])
            start = SimState(Backend.MUJOCO, elapsed_steps=0, physics=rng.normal(size=4))
            segment = Segment(observations, rng.normal(size=(STEPS, 1)), start)
            recorded.append(RecordedSegment(segment, -np.square(observations[:, 0] - 1.5), 0))
        query = RatingQuery(f"q{q}", "Walker2d-v5", tuple(r.segment for r in recorded))
        ratings = tuple(int(np.clip(round(10 + 1.5 * r.true_rewards.mean()), 1, 10)) for r in recorded)
        store.add_query(query, PER_QUERY)
        store.add_recordings(query, [(r,) for r in recorded])
        store.answered(RatingReply(f"q{q}", "oracle", ratings), latency_s=0.1)
    store.close()
    return run_dir


def test_a_model_of_the_first_items_misranks_the_last_segments_and_one_of_most_ranks_them(tmp_path: Path) -> None:
    run_dir = _run(tmp_path / "run", queries=40)
    few, most = measure(run_dir, FeedbackType.RATING, [24, 300])
    assert (few.items, most.items) == (24, 304)  # whole queries of 8
    assert few.last_r is not None and few.last_r < -0.5  # it learnt "further is better" before the peak
    assert most.last_r is not None and most.last_r > 0.8
    assert most.next_r is not None and most.next_r > 0.8


def test_a_run_without_the_type_or_not_a_run_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = _run(tmp_path / "run", queries=2)
    assert main([str(run_dir), "--type", "comparison", "--sizes", "8"]) == 2
    assert "answered no comparison query" in capsys.readouterr().err
    assert main([str(tmp_path), "--type", "rating"]) == 2
    assert "not a learner run" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(run_dir), "--type", "rating", "--sizes", "eight"])
