"""The expert ensemble: SB3 checkpoints (PPO or SAC) with their observation normalisation, or the
same policies as plain arrays (``.policy.npz``, see ``experts.policy_file``).

Layout of an expert directory, per environment::

    <expert_dir>/<env_id>/<name>.zip              experts (demonstrations, corrections, calibration)
    <expert_dir>/<env_id>/<name>.obs_norm.npz     optional: mean, var, clip_obs, epsilon
    <expert_dir>/<env_id>/checkpoints/<name>.zip  optional: checkpoints of rising quality (calibration)
    <expert_dir>/<env_id>/<name>.policy.npz       an expert as arrays, normalisation inside (and so
                                                  in checkpoints/): what the project ships

Normalisation is stored as a plain ``.npz`` (loaded with ``allow_pickle=False``) instead of SB3's
pickled ``VecNormalize``. Expert ``.zip`` files are local, trusted files in SB3's standard format.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from common.files import save_npz
from experts import SHIPPED_EXPERT_DIR

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC}



class ExpertLoadError(ValueError):
    """An expert file is missing, malformed, or of an unsupported algorithm."""


@dataclass(frozen=True)
class ObsNormalization:
    """SB3 ``VecNormalize`` observation statistics, applied as it does: clip((x - mean) / sqrt(var + eps))."""

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float
    count: float = 0.0
    """How many observations the statistics were computed from (lets training resume)."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)

    def save(self, path: Path) -> None:
        np.savez(path, mean=self.mean, var=self.var, clip_obs=self.clip_obs, epsilon=self.epsilon, count=self.count)

    @classmethod
    def load(cls, path: Path) -> ObsNormalization:
        with np.load(path, allow_pickle=False) as data:
            count = float(data["count"]) if "count" in data else 0.0
            return cls(data["mean"], data["var"], float(data["clip_obs"]), float(data["epsilon"]), count)


def save_vec_normalize(venv: VecEnv, path: Path) -> None:
    """Save the statistics of a ``VecNormalize`` (nothing for another env): observations, in the
    ``ObsNormalization`` format, and returns too, so that training can resume where it stopped."""
    if not isinstance(venv, VecNormalize):
        return
    obs_rms, ret_rms = venv.obs_rms, venv.ret_rms
    assert isinstance(obs_rms, RunningMeanStd), "dict observation spaces are not supported"
    save_npz(path, mean=obs_rms.mean, var=obs_rms.var, count=obs_rms.count, clip_obs=venv.clip_obs,
             epsilon=venv.epsilon, ret_mean=ret_rms.mean, ret_var=ret_rms.var, ret_count=ret_rms.count)  # fmt: skip


def load_vec_normalize(venv: VecEnv, path: Path) -> bool:
    """Restore what ``save_vec_normalize`` saved into a ``VecNormalize``; whether there was anything."""
    if not isinstance(venv, VecNormalize) or not path.is_file():
        return False
    obs_rms, ret_rms = venv.obs_rms, venv.ret_rms
    assert isinstance(obs_rms, RunningMeanStd), "dict observation spaces are not supported"
    with np.load(path, allow_pickle=False) as data:
        obs_rms.mean, obs_rms.var = data["mean"], data["var"]
        obs_rms.count = float(data["count"]) if "count" in data else obs_rms.count
        if "ret_mean" in data:
            ret_rms.mean, ret_rms.var, ret_rms.count = data["ret_mean"], data["ret_var"], float(data["ret_count"])
    return True


def normalization_path(model_path: Path) -> Path:
    return model_path.with_name(model_path.name.removesuffix(".zip") + ".obs_norm.npz")


def detect_algorithm(path: Path) -> str:
    """Tell PPO from SAC by the hyperparameters stored in the zip's ``data`` JSON."""
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as error:
        raise ExpertLoadError(f"{path}: not an SB3 checkpoint ({error})") from None
    if "target_entropy" in data:
        return "sac"
    if "n_epochs" in data and "clip_range" in data:
        return "ppo"
    raise ExpertLoadError(f"{path}: only PPO and SAC checkpoints are supported")


@dataclass
class Expert:
    """One policy: acts deterministically on raw observations.

    Attributes:
        name: file name without ``.zip``.
        path: the checkpoint.
        algorithm: ``"ppo"`` or ``"sac"``.
        gamma: the discount it was trained with (returns are discounted with it).
    """

    name: str
    path: Path
    algorithm: str
    gamma: float
    policy: Callable[[np.ndarray], np.ndarray]
    """Deterministic actions of normalised observations (an SB3 model's ``predict``, or arrays')."""
    normalization: ObsNormalization | None

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of raw observations ``(B, *obs_shape)``."""
        obs = observations if self.normalization is None else self.normalization(observations)
        return np.asarray(self.policy(obs.astype(np.float32)))


def expert_name(path: Path) -> str:
    """``ppo_seed0`` of ``ppo_seed0.zip`` or ``ppo_seed0.policy.npz``."""
    return path.name.removesuffix(".zip").removesuffix(".policy.npz")


def load_expert(path: Path) -> Expert:
    """Load one checkpoint (and its normalisation, if present) on the CPU."""
    if not path.is_file():
        raise ExpertLoadError(f"{path}: no such expert file")
    if path.name.endswith(".policy.npz"):
        from experts.policy_file import PolicyFile  # it imports this module

        arrays = PolicyFile.load(path)
        # Its normalisation is applied inside its own act: the Expert's stays None.
        return Expert(expert_name(path), path, arrays.algorithm, arrays.gamma, arrays.act, None)
    algorithm = detect_algorithm(path)
    model = ALGORITHMS[algorithm].load(path, device="cpu")
    norm_path = normalization_path(path)
    normalization = ObsNormalization.load(norm_path) if norm_path.is_file() else None
    return Expert(
        name=expert_name(path),
        path=path,
        algorithm=algorithm,
        gamma=float(model.gamma),  # type: ignore[attr-defined]
        policy=lambda obs: model.predict(obs, deterministic=True)[0],
        normalization=normalization,
    )


@dataclass(frozen=True)
class ExpertFiles:
    """Where an environment's experts and checkpoints lie on disk."""

    experts: tuple[Path, ...]
    checkpoints: tuple[Path, ...]

    @classmethod
    def find(cls, expert_dir: Path | None, env_id: str) -> ExpertFiles:
        if expert_dir is None:
            return cls((), ())
        env_dir = expert_dir / env_id
        return cls(
            experts=_policies(env_dir),
            checkpoints=_policies(env_dir / "checkpoints"),
        )

    def fingerprint(self) -> str:
        """A hash of names, sizes and contents' first bytes: changes when the experts change."""
        digest = hashlib.sha256()
        for path in (*self.experts, *self.checkpoints):
            digest.update(path.name.encode())
            digest.update(str(path.stat().st_size).encode())
            with path.open("rb") as file:
                digest.update(hashlib.sha256(file.read()).digest())
        return digest.hexdigest()[:16]


def _policies(directory: Path) -> tuple[Path, ...]:
    """The SB3 zips and policy files of a directory, sorted (a name in both formats: the zip)."""
    zips = sorted(directory.glob("*.zip"))
    names = {expert_name(p) for p in zips}
    arrays = [p for p in sorted(directory.glob("*.policy.npz")) if expert_name(p) not in names]
    return tuple(sorted([*zips, *arrays]))


def demo_expert_dir(env_id: str, given: Path | None) -> Path:
    """Where the demos take experts from: ``given``, else the shipped ones of ``env_id``, else
    ``demo_experts/`` (where the demos train a small expert if it has none)."""
    if given is not None:
        return given
    return SHIPPED_EXPERT_DIR if ExpertFiles.find(SHIPPED_EXPERT_DIR, env_id).experts else Path("demo_experts")
