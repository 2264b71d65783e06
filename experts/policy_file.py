"""Experts as plain arrays: the deterministic actor of an SB3 PPO or SAC model, without SB3.

What the oracle needs of an expert is its deterministic action. A ``.policy.npz`` keeps exactly
that: the actor's linear layers, its activations, how actions leave the network (clipped for PPO,
tanh-squashed and rescaled for SAC, argmax for discrete PPO), the observation normalisation and
the discount. No optimiser state, no critic, no pickle (loaded with ``allow_pickle=False``), a
few hundred KB per expert, and independent of the SB3 version that trained it. ``act`` computes
the same actions as ``model.predict(obs, deterministic=True)`` (tested to float32 precision).

File fields: ``meta`` (a JSON string: format, algorithm, gamma, activation names, kind of
output), ``w{i}``/``b{i}`` for each linear layer in order (hidden layers, then the output layer),
``low``/``high`` for continuous actions, and the normalisation's ``norm_mean``, ``norm_var``,
``norm_clip``, ``norm_eps`` when the expert trained on normalised observations.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm

from common.files import save_npz
from experts.loading import ExpertLoadError, ObsNormalization

POLICY_SUFFIX = ".policy.npz"
FORMAT = "policy-npz-1"
_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "Tanh": np.tanh,
    "ReLU": lambda x: np.maximum(x, 0.0),
    "ELU": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "LeakyReLU": lambda x: np.where(x > 0, x, 0.01 * x),
}


@dataclass(frozen=True)
class PolicyFile:
    """A deterministic actor as arrays.

    Attributes:
        output: ``clip`` (PPO, continuous: the mean, clipped to the bounds), ``tanh`` (SAC: the
            squashed mean, rescaled to the bounds) or ``argmax`` (PPO, discrete).
    """

    algorithm: str
    gamma: float
    activations: tuple[str, ...]
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    output: str
    low: np.ndarray | None
    high: np.ndarray | None
    normalization: ObsNormalization | None

    def act(self, observations: np.ndarray) -> np.ndarray:
        """Deterministic actions for raw observations ``(B, *obs_shape)``."""
        x = np.asarray(observations, dtype=np.float64)
        if self.normalization is not None:
            x = self.normalization(x)
        x = x.reshape(len(x), -1).astype(np.float32)
        for w, b, name in zip(self.weights[:-1], self.biases[:-1], self.activations, strict=True):
            x = _ACTIVATIONS[name](x @ w.T + b).astype(np.float32)
        out = x @ self.weights[-1].T + self.biases[-1]
        if self.output == "argmax":
            return np.argmax(out, axis=1).astype(np.int64)
        assert self.low is not None and self.high is not None
        if self.output == "tanh":
            return (self.low + 0.5 * (np.tanh(out) + 1.0) * (self.high - self.low)).astype(np.float32)
        return np.clip(out, self.low, self.high).astype(np.float32)

    def save(self, path: Path) -> None:
        meta = {
            "format": FORMAT,
            "algorithm": self.algorithm,
            "gamma": self.gamma,
            "activations": list(self.activations),
            "output": self.output,
        }
        arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta))}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        if self.low is not None and self.high is not None:
            arrays["low"], arrays["high"] = self.low, self.high
        if self.normalization is not None:
            n = self.normalization
            arrays.update(
                norm_mean=n.mean, norm_var=n.var, norm_clip=np.array(n.clip_obs), norm_eps=np.array(n.epsilon)
            )
        save_npz(path, compressed=True, **arrays)

    @classmethod
    def load(cls, path: Path) -> PolicyFile:
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("format") != FORMAT:
                    raise ExpertLoadError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
                n_layers = len(meta["activations"]) + 1
                weights = tuple(data[f"w{i}"].astype(np.float32) for i in range(n_layers))
                biases = tuple(data[f"b{i}"].astype(np.float32) for i in range(n_layers))
                low = data["low"].astype(np.float32) if "low" in data else None
                high = data["high"].astype(np.float32) if "high" in data else None
                normalization = None
                if "norm_mean" in data:
                    normalization = ObsNormalization(
                        data["norm_mean"], data["norm_var"], float(data["norm_clip"]), float(data["norm_eps"])
                    )
        except (OSError, KeyError, ValueError, json.JSONDecodeError) as error:
            raise ExpertLoadError(f"{path}: not a policy file ({type(error).__name__}: {error})") from None
        unknown = set(meta["activations"]) - set(_ACTIVATIONS)
        if unknown or meta["output"] not in ("clip", "tanh", "argmax"):
            raise ExpertLoadError(f"{path}: unsupported activations {sorted(unknown)} or output {meta['output']!r}")
        return cls(
            meta["algorithm"], float(meta["gamma"]), tuple(meta["activations"]), weights, biases, meta["output"],
            low, high, normalization,
        )  # fmt: skip


def _linear_stack(modules: list[torch.nn.Module]) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
    weights, biases, activations = [], [], []
    for module in modules:
        if isinstance(module, torch.nn.Linear):
            weights.append(module.weight.detach().cpu().numpy().astype(np.float32))
            biases.append(module.bias.detach().cpu().numpy().astype(np.float32))
        elif type(module).__name__ in _ACTIVATIONS:
            activations.append(type(module).__name__)
        elif not isinstance(module, torch.nn.Identity | torch.nn.Flatten):
            raise ExpertLoadError(
                f"cannot export a {type(module).__name__} layer (only Linear and {list(_ACTIVATIONS)})"
            )
    if len(activations) != len(weights) - 1:
        raise ExpertLoadError("expected one activation after every hidden linear layer, none after the output")
    return weights, biases, activations


def export_policy(model: BaseAlgorithm, normalization: ObsNormalization | None, algorithm: str) -> PolicyFile:
    """The deterministic actor of a PPO or SAC ``model`` (MLP policies on flat observations)."""
    policy = model.policy
    space = model.action_space
    if algorithm == "ppo":
        hidden = list(policy.mlp_extractor.policy_net)  # type: ignore[union-attr, arg-type]
        head = policy.action_net  # type: ignore[union-attr]
        output = "argmax" if isinstance(space, spaces.Discrete) else "clip"
    elif algorithm == "sac":
        hidden = list(policy.actor.latent_pi)  # type: ignore[union-attr, arg-type]
        head = policy.actor.mu  # type: ignore[union-attr]
        output = "tanh"
    else:
        raise ExpertLoadError(f"only PPO and SAC experts can be exported, not {algorithm!r}")
    weights, biases, activations = _linear_stack([*hidden, head])  # type: ignore[list-item]
    low = high = None
    if isinstance(space, spaces.Box):
        low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    return PolicyFile(
        algorithm, float(model.gamma), tuple(activations), tuple(weights), tuple(biases), output,  # type: ignore[attr-defined]
        low, high, normalization,
    )  # fmt: skip
