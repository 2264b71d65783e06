"""The experts shipped in the package: found by default, and per environment the oracle corrects
bad behaviour with better behaviour and demonstrates from the given state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experts.loading import SHIPPED_EXPERT_DIR, ExpertFiles, demo_expert_dir
from experts.model_card import ensemble_and_paper_means
from ground_truth.config import WorldConfig
from oracle_server.cli import configs_from_args
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from protocol import CorrectionQuery, CorrectionReply, DemonstrationQuery, DemonstrationReply
from simulation.registry import ENV_IDS
from simulation.segments import discounted_return, random_segments
from simulation.simulators import make_simulator, replay

SHIPPED = [env for env in ENV_IDS if ExpertFiles.find(SHIPPED_EXPERT_DIR, env).experts]


def test_the_oracle_takes_the_shipped_experts_by_default() -> None:
    oracle, _, _ = configs_from_args(["--env", "Hopper-v5"])
    assert oracle.world.expert_dir == SHIPPED_EXPERT_DIR
    none, _, _ = configs_from_args(["--env", "Hopper-v5", "--no-experts"])
    assert none.world.expert_dir is None
    assert WorldConfig("Hopper-v5").expert_dir == SHIPPED_EXPERT_DIR, "library and command line agree"
    assert demo_expert_dir("Hopper-v5", None) == SHIPPED_EXPERT_DIR
    assert demo_expert_dir("Hopper-v5", Path("mine")) == Path("mine")


def test_every_environment_ships_experts_checkpoints_and_a_record() -> None:
    missing = sorted(set(ENV_IDS) - set(SHIPPED))
    assert not missing, f"no shipped experts for {missing}"
    for env in SHIPPED:
        files = ExpertFiles.find(SHIPPED_EXPERT_DIR, env)
        assert all(p.name.endswith(".policy.npz") for p in (*files.experts, *files.checkpoints)), "arrays only"
        assert files.checkpoints, f"{env}: checkpoints of rising quality for the calibration set"
        assert (SHIPPED_EXPERT_DIR / env / "evaluation.json").is_file()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_shipped_experts_meet_their_targets(env_id: str) -> None:
    """MuJoCo: the kept experts' mean return is >= 80 % of the paper's best four. highway-env and
    Meta-World (no scores in the paper): each expert beats uniformly random actions by more than two
    standard errors of the difference in mean return, and crashes less (highway) or succeeds in at
    least half the episodes where random actions never do (Meta-World)."""
    record = json.loads((SHIPPED_EXPERT_DIR / env_id / "evaluation.json").read_text())
    ours, paper_mean = ensemble_and_paper_means(record)  # the figures the model card prints
    if paper_mean is not None:
        assert ours >= 0.8 * paper_mean, f"{env_id}: {ours:.1f} vs the paper's {paper_mean:.1f}"
        return
    kept, random = [record["experts"][seed] for seed in record["kept"]], record["random"]
    for expert in kept:
        standard_error = np.sqrt(sum(np.var(r, ddof=1) / len(r) for r in (expert["returns"], random["returns"])))
        assert expert["mean"] - random["mean"] > 2 * standard_error, f"{env_id}: {expert['mean']:.1f} vs {random}"
        if random["crash_rate"] is not None:
            assert expert["crash_rate"] < random["crash_rate"], f"{env_id}: crashes as often as random actions"
        if random["success_rate"] is not None:
            assert expert["success_rate"] >= 0.5 and random["success_rate"] == 0, f"{env_id}: {expert['success_rate']}"


@pytest.mark.slow
@pytest.mark.parametrize("env_id", SHIPPED)
def test_a_correction_beats_the_segment_and_a_demonstration_starts_where_asked(env_id: str, tmp_path: Path) -> None:
    config = OracleConfig(WorldConfig(
        env_id=env_id,
        expert_dir=SHIPPED_EXPERT_DIR,
        state_dir=tmp_path,
        n_workers=0,
        n_clusters=10,
        segment_length=15,
        calibration_steps=100,  # highway-env steps cost 10-20 ms: keep the calibration small
        calibration_segments=4,
    ))
    oracle = Oracle.create(config, "shipped")
    sim = make_simulator(env_id)
    try:
        segments = random_segments(env_id, 3, 15, seed=1)
        gamma = oracle.world.calibration.gamma
        corrections = oracle.answer(CorrectionQuery("c", env_id, segments=tuple(segments)))
        assert isinstance(corrections, CorrectionReply)
        better = 0
        for segment, correction in zip(segments, corrections.corrections, strict=True):
            assert correction is not None
            if correction.segment is None:
                continue
            assert len(correction.segment) <= len(segment)
            original = discounted_return(replay(sim, segment, rtol=1e-5, atol=1e-5), gamma)
            corrected = discounted_return(replay(sim, correction.segment, rtol=1e-5, atol=1e-5), gamma)
            assert corrected > original, "a correction is returned only when it beats the segment"
            better += 1
        assert better >= 1, "the experts beat at least one random segment"
        demos = oracle.answer(DemonstrationQuery("d", env_id, starts=(segments[0].start,), horizon=10))
        assert isinstance(demos, DemonstrationReply) and demos.demonstrations[0] is not None
        demo = demos.demonstrations[0]
        assert np.array_equal(demo.start.physics, segments[0].start.physics)  # type: ignore[arg-type]
        replay(sim, demo, rtol=1e-5, atol=1e-5)  # it starts from the given state and replays exactly
    finally:
        sim.close()
        oracle.close()
