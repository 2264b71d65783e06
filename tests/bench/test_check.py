"""The 300k check's verdict: any learned config against the true reward, met or missed per figure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.learning.check import verdict


def record(config: str, final: float, training: float, segment: float = 0.5, sitting: str = "a") -> str:
    return json.dumps({"env": "HalfCheetah-v5", "seed": 0, "config": config, "eval_return_mean": final,
                       "train_final_return": training, "reward_correlation": {"segment": segment},
                       "feedback": {"comparison": 10}, "steps_per_s": 100.0, "sitting": sitting})  # fmt: skip


def test_a_named_config_is_checked_figure_by_figure(tmp_path: Path) -> None:
    results = tmp_path / "check.jsonl"
    results.write_text("\n".join([record("true", 4000, 3000), record("mix", 100, 100, -0.2),
                                  record("mix+shift0", 2400, 1400)]) + "\n")  # fmt: skip
    met, text = verdict(results, "HalfCheetah-v5", 0, "mix+shift0")
    assert not met
    assert "final policy (deterministic, 10 episodes): mix+shift0 2400, true 4000, ratio 0.60 (met" in text
    assert "last 20 training episodes: mix+shift0 1400, true 3000, ratio 0.47 (MISSED" in text
    assert verdict(results, "HalfCheetah-v5", 0)[0] is False  # the default: mix
    results.write_text(record("true", 4000, 3000) + "\n" + record("mix", 3000, 2000) + "\n")
    met, text = verdict(results, "HalfCheetah-v5", 0)
    assert met is True and "steps/s mix 100, true 100 (side by side)" in text
    # the true reward's run is deterministic and reused: a mix run later is no speed comparison with it
    results.write_text(record("true", 4000, 3000) + "\n" + record("mix", 3000, 2000, sitting="b") + "\n")
    assert "(in different sittings: not a speed comparison)" in verdict(results, "HalfCheetah-v5", 0)[1]


def test_a_missing_record_is_named(tmp_path: Path) -> None:
    results = tmp_path / "check.jsonl"
    results.write_text(record("true", 4000, 3000) + "\n")
    with pytest.raises(KeyError, match="no HalfCheetah-v5 seed 0 record of mix_gate_agent"):
        verdict(results, "HalfCheetah-v5", 0, "mix_gate_agent")
