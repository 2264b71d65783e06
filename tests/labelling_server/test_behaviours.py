"""Which behaviours people choose among on continuous control, and what the page calls them."""

from __future__ import annotations

import json
from pathlib import Path

from experts import SHIPPED_EXPERT_DIR
from labelling_server.behaviours import choose_behaviours
from tests.support import TEST_ENV


def _policies(directory: Path, *names: str) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name in names:
        (directory / f"{name}.policy.npz").write_bytes(b"")  # chosen by name: never loaded here


def test_the_shipped_hopper_offers_a_run_at_a_third_two_thirds_and_its_end() -> None:
    offered = choose_behaviours(SHIPPED_EXPERT_DIR, TEST_ENV, ["sac_seed0", "sac_seed1"])
    assert [b.label for b in offered] == [
        "random actions",
        "checkpoint at 28 % of training (100,000 of 352,112 steps)",
        "checkpoint at 57 % of training (200,000 of 352,112 steps)",
        "final expert sac_seed1 (100 % of training, 352,112 steps)",
    ]
    assert [b.checkpoint.name if b.checkpoint else b.expert for b in offered] == [
        None, "seed1_step_000100000.policy.npz", "seed1_step_000200000.policy.npz", 1,
    ]  # fmt: skip


def test_without_a_record_of_training_the_steps_are_said(tmp_path: Path) -> None:
    env_dir = tmp_path / TEST_ENV
    _policies(env_dir, "ppo_seed0", "ppo_seed1")
    _policies(env_dir / "checkpoints", *(f"ppo_seed1_{s:09d}" for s in (1024, 2048, 3072, 4096)), "ppo_seed0_000002048")
    labels = [b.label for b in choose_behaviours(tmp_path, TEST_ENV, ["ppo_seed0", "ppo_seed1"])]
    assert labels == [
        "random actions",
        "checkpoint after 1,024 training steps",
        "checkpoint after 3,072 training steps",
        "final expert ppo_seed1 (the end of its training)",
    ], "the run with the most checkpoints, those nearest a third and two thirds of its last (not offered)"
    (env_dir / "evaluation.json").write_text(json.dumps({"experts": {"seed1": {"timesteps": 4096}}}))
    labels = [b.label for b in choose_behaviours(tmp_path, TEST_ENV, ["ppo_seed0", "ppo_seed1"])]
    assert labels[1:3] == [
        "checkpoint at 25 % of training (1,024 of 4,096 steps)",
        "checkpoint at 75 % of training (3,072 of 4,096 steps)",
    ], "a checkpoint at the end of training is the expert itself: not offered twice"


def test_without_checkpoints_every_expert_and_random_actions_are_offered(tmp_path: Path) -> None:
    _policies(tmp_path / TEST_ENV, "a", "b")
    offered = choose_behaviours(tmp_path, TEST_ENV, ["a", "b"])
    assert [(b.label, b.expert, b.checkpoint) for b in offered] == [
        ("random actions", None, None), ("expert a", 0, None), ("expert b", 1, None),
    ]  # fmt: skip
    assert [b.label for b in choose_behaviours(None, TEST_ENV, [])] == ["random actions"]
