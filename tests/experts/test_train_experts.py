"""oracle-train-experts and oracle-model-card on a tiny budget: layout, resume, evaluation, card."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import pytest
from stable_baselines3 import SAC

from experts.loading import ExpertFiles, load_expert
from experts.model_card import main as model_card
from experts.recipes import load_recipes
from experts.train import evaluate
from experts.train import main as train_experts
from experts.training import REPLAY_BUFFER, RunMismatch, _run_lock, train_seed
from tests.support import TEST_ENV

NORMALIZED_ENV = "Walker2d-v5"
"""An environment whose recipe is PPO with observation normalisation (Hopper's is now SAC without)."""


def test_every_environment_has_a_cited_recipe() -> None:
    recipes = load_recipes()
    assert len(recipes) == 10
    for recipe in recipes.values():
        assert recipe.algorithm in ("ppo", "sac") and recipe.timesteps > 0 and 0 < recipe.gamma <= 1
        assert recipe.source, f"{recipe.env_id} cites no source"
        recipe.sb3_policy_kwargs()  # activation names resolve


def test_highway_evaluations_count_crashes_and_meta_world_ones_successes() -> None:
    highway = evaluate(None, "highway-fast-v0", episodes=2, seed=0)
    assert highway.crash_rate is not None and 0 <= highway.crash_rate <= 1 and highway.success_rate is None
    mujoco = evaluate(None, TEST_ENV, episodes=1, seed=0)
    assert mujoco.crash_rate is None and mujoco.success_rate is None


@pytest.mark.slow
def test_train_keep_resume_and_card(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = [
        "--env",
        NORMALIZED_ENV,
        "--seeds",
        "2",
        "--keep",
        "1",
        "--timesteps",
        "2048",
        "--episodes",
        "2",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    assert train_experts(args) == 0
    assert re.search(r"seed 1: checkpoint at [\d,]+ steps \(\d+ steps/s\)", capsys.readouterr().out), (
        "without a progress bar, the log still shows progress"
    )
    files = ExpertFiles.find(tmp_path, NORMALIZED_ENV)
    assert len(files.experts) == 1 and files.checkpoints, (
        "one kept expert, with its checkpoints, where the oracle looks"
    )
    assert load_expert(files.experts[0]).normalization is not None
    record = json.loads((tmp_path / NORMALIZED_ENV / "evaluation.json").read_text())
    assert set(record["experts"]) == {"seed0", "seed1"} and len(record["kept"]) == 1
    kept = record["kept"][0]
    assert record["experts"][kept]["mean"] == max(e["mean"] for e in record["experts"].values())
    assert all(len(e["returns"]) == 2 for e in record["experts"].values())
    assert len(record["random"]["returns"]) == 2, "the random-policy baseline, over as many episodes"

    capsys.readouterr()
    assert train_experts(args) == 0  # resumable: finished seeds are not trained again
    assert capsys.readouterr().out.count("done already") == 2

    capsys.readouterr()
    assert train_experts([*args, "--evaluate-only", "--episodes", "3"]) == 0  # more episodes, no training
    out = capsys.readouterr().out
    assert "done already" not in out and "resuming" not in out
    again = json.loads((tmp_path / NORMALIZED_ENV / "evaluation.json").read_text())
    assert all(len(e["returns"]) == 3 for e in again["experts"].values()) and len(again["random"]["returns"]) == 3
    assert again["experts"]["seed0"]["timesteps"] == record["experts"]["seed0"]["timesteps"]
    assert train_experts([*args, "--evaluate-only", "--seeds", "3"]) == 2, "seed 2 was never trained"

    card = tmp_path / "experts.md"
    assert model_card(["--dir", str(tmp_path), "--out", str(card)]) == 0
    text = card.read_text()
    assert f"## {NORMALIZED_ENV}" in text and "of the paper (target ≥ 80 %)" in text and "No experts here yet" in text
    assert "Uniformly random actions:" in text


@pytest.mark.slow
def test_a_time_limited_seed_is_continued_not_taken_as_done(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["--env", NORMALIZED_ENV, "--seeds", "1", "--keep", "1", "--timesteps", "2048", "--episodes", "1"]
    base += ["--out", str(tmp_path), "--no-progress"]
    assert train_experts([*base, "--time-limit", "0.0001"]) == 0
    record_path = tmp_path / NORMALIZED_ENV / "runs" / "seed0" / "training.json"
    first = json.loads(record_path.read_text())
    assert first["stopped_by_time_limit"] and first["timesteps"] < 2048
    capsys.readouterr()
    assert train_experts(base) == 0
    out = capsys.readouterr().out
    assert "done already" not in out and "resuming from" in out
    second = json.loads(record_path.read_text())
    assert second["timesteps"] >= 2048 and not second["stopped_by_time_limit"]
    assert second["wall_s"] > first["wall_s"], "wall time adds up over resumes"


@pytest.mark.slow
def test_a_time_limited_sac_seed_keeps_its_replay_buffer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recipe = replace(
        load_recipes()[TEST_ENV],
        algorithm="sac",
        timesteps=3000,
        n_envs=1,
        algorithm_kwargs={"learning_starts": 50, "buffer_size": 5000, "batch_size": 32},
        policy_kwargs={"net_arch": [16, 16]},
    )
    run_dir = tmp_path / "seed0"
    train_seed(recipe, 0, run_dir, time_limit_s=2.0, progress_bar=False)  # SAC updates: ~10 s for all 3000
    buffer = run_dir / REPLAY_BUFFER
    assert buffer.is_file(), "a stopped SAC seed keeps its replay buffer"
    stopped = SAC.load(sorted((run_dir / "checkpoints").glob("step_*.zip"))[-1], device="cpu")
    stopped.load_replay_buffer(buffer)
    # The step during which the deadline struck is not stored (SB3 stops before storing it).
    assert stopped.replay_buffer is not None and stopped.replay_buffer.size() == stopped.num_timesteps - 1 > 50
    train_seed(recipe, 0, run_dir, time_limit_s=600, progress_bar=False)
    assert not buffer.is_file(), "a finished seed drops it"
    record = json.loads((run_dir / "training.json").read_text())
    assert record["timesteps"] >= 3000 and not record["stopped_by_time_limit"]


@pytest.mark.slow
def test_a_run_of_another_algorithm_is_not_continued(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["--env", NORMALIZED_ENV, "--seeds", "1", "--timesteps", "4096", "--out", str(tmp_path), "--no-progress"]
    assert train_experts([*base, "--time-limit", "0.0001"]) == 0  # a PPO seed, stopped early: resumable
    record_path = tmp_path / NORMALIZED_ENV / "runs" / "seed0" / "training.json"
    assert json.loads(record_path.read_text())["algorithm"] == "ppo"
    sac = replace(load_recipes()[NORMALIZED_ENV], algorithm="sac", n_envs=1, algorithm_kwargs={}, policy_kwargs={})
    with pytest.raises(RunMismatch, match=r"its training\.json says PPO.*Move .* aside"):
        train_seed(sac, 0, record_path.parent, time_limit_s=60, progress_bar=False)
    record = json.loads(record_path.read_text())
    del record["algorithm"]  # as runs written before the record named it
    record_path.write_text(json.dumps(record))
    with pytest.raises(RunMismatch, match=r"cannot continue step_.* with the recipe's SAC"):
        train_seed(sac, 0, record_path.parent, time_limit_s=60, progress_bar=False)


@pytest.mark.slow
def test_one_chosen_seed_trains_alone_leaving_the_ensemble(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["--env", NORMALIZED_ENV, "--timesteps", "2048", "--episodes", "1", "--out", str(tmp_path), "--no-progress"]
    env_dir = tmp_path / NORMALIZED_ENV
    assert train_experts([*base, "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "seed 1 only" in out and "ensemble in" in out and "unchanged" in out and "--evaluate-only" in out
    assert (env_dir / "runs" / "seed1" / "final.zip").is_file() and not (env_dir / "runs" / "seed0").exists()
    assert not list(env_dir.glob("*.zip")) and not (env_dir / "evaluation.json").exists(), "no ensemble picked"
    assert train_experts([*base, "--seed", "0"]) == 0  # as a second process would, on the other core
    assert train_experts([*base, "--evaluate-only", "--seeds", "2", "--keep", "1"]) == 0
    record = json.loads((env_dir / "evaluation.json").read_text())
    assert set(record["experts"]) == {"seed0", "seed1"} and len(record["kept"]) == 1
    assert len(ExpertFiles.find(tmp_path, NORMALIZED_ENV).experts) == 1
    with pytest.raises(SystemExit):
        train_experts([*base, "--seed", "0", "--evaluate-only"])


def test_a_seed_training_in_another_process_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / TEST_ENV / "runs" / "seed0"
    with _run_lock(run_dir):  # flock conflicts between open files, in one process as across two
        code = train_experts(["--env", TEST_ENV, "--seeds", "1", "--out", str(tmp_path), "--no-progress"])
        assert code == 2
        assert "seed0 is being trained by another process" in capsys.readouterr().err
        assert not (run_dir / "checkpoints").exists(), "nothing of the run was touched"
    with _run_lock(run_dir):
        pass  # released with the first holder: a killed run leaves no stale lock either
