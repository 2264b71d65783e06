"""``bench.learning.level_check``: a finished run's learnt survival shift refitted from its own answers, against the
level its recorded true returns imply, over a real ``FeedbackStore`` and a real ``reward_models.npz``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench.learning.level_check import check, main
from learner_client.feedback.records import FeedbackStore
from learner_client.messages import ModelMessage, save_model_message
from learner_client.reward.model import RewardNetConfig
from learner_client.segments import RecordedSegment
from protocol import Backend, ComparisonQuery, ComparisonReply, FeedbackType, Preference, Segment, SimState
from tests.support.rewards import linear_model, on_feature

STEPS, PER_QUERY, OBS, ACT = 20, 8, 3, 2
ALIVE = 2.0
"""Each step alive pays this under the answers' reward, ``x0 + ALIVE``."""
MEAN, STD = 0.5, 1.5
"""The run's standardisation of its one model (which scores ``x0``): ``J = (x0 - MEAN) / STD``, so the true level
is ``(MEAN + ALIVE) / STD``."""


def _run(run_dir: Path, queries: int = 40) -> Path:
    run_dir.mkdir()
    rng = np.random.default_rng(0)
    config = {"env_id": "Hopper-v5", "seed": 0, "segment_length": STEPS, "combination": "mean", "reward_shift": 0.0,
              "gate_by_validation": False, "gate_power": 1.0, "reward_clip": False, "learn_shift": True}  # fmt: skip
    (run_dir / "config.json").write_text(json.dumps(config))
    model = linear_model(on_feature([1.0, 1.0], dim=OBS + ACT))
    save_model_message(ModelMessage(
        version=3, trained=(FeedbackType.COMPARISON,), net_config=RewardNetConfig(hidden=(4,), n_masks=2, scale=1.0),
        input_dim=OBS + ACT, states=({k: v.numpy().copy() for k, v in model.state_dict().items()},),
        encoder={"mean": np.zeros(OBS + ACT, np.float32), "std": np.ones(OBS + ACT, np.float32)},
        stats_mean=np.array([MEAN]), stats_var=np.array([STD**2]), stats_count=1e6, level=1.0,
    ), run_dir / "reward_models.npz")  # fmt: skip
    store = FeedbackStore(run_dir / "feedback.sqlite")
    for q in range(queries):
        pairs, recorded = [], []
        for _ in range(PER_QUERY):
            sides = []
            for _ in range(2):
                steps = STEPS if rng.random() < 0.5 else int(rng.integers(3, STEPS))  # cut short by a fall
                observations = rng.normal(loc=rng.normal(), size=(steps, OBS))
                start = SimState(Backend.MUJOCO, elapsed_steps=0, physics=rng.normal(size=4))
                segment = Segment(observations, rng.normal(size=(steps, ACT)), start)
                sides.append(RecordedSegment(segment, observations[:, 0] + ALIVE, 0))
            pairs.append((sides[0].segment, sides[1].segment))
            recorded.append(tuple(sides))
        values = [(float(a.true_rewards.sum()), float(b.true_rewards.sum())) for a, b in recorded]
        preferences = tuple(Preference.FIRST if va > vb else Preference.SECOND for va, vb in values)
        query = ComparisonQuery(f"q{q}", "Hopper-v5", tuple(pairs))
        store.add_query(query, PER_QUERY)
        store.add_recordings(query, recorded)
        store.answered(ComparisonReply(f"q{q}", "oracle", preferences), latency_s=0.1)
    store.close()
    return run_dir


def test_the_learnt_level_of_a_run_matches_the_level_of_its_true_returns(tmp_path: Path) -> None:
    result = check(_run(tmp_path / "run"))
    expected = (MEAN + ALIVE) / STD
    assert result.true_level is not None and abs(result.true_level - expected) < 1e-3  # exact: J is x0's own scale
    assert result.learnt is not None and abs(result.learnt - expected) < 0.2 * expected, result.learnt
    assert set(result.sources) == {"comparison"} and result.paid_shift == 1.0  # the run paid its own level
    assert result.fit_cpu_s > 0.0


def test_not_a_run_is_a_clear_error_and_the_table_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run_dir = _run(tmp_path / "run", queries=20)
    table = tmp_path / "level.md"
    assert main([str(run_dir), str(tmp_path), "--results", str(table)]) == 2  # one run of two failed
    assert "not a learner run" in capsys.readouterr().err
    text = table.read_text()
    assert "| run | learnt level |" in text and f"`{run_dir}`" in text
