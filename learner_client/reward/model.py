"""Reward models of (state, action): one MLP per feedback type, each a Masksembles ensemble.

All types live in one module with stacked weights, so scoring a batch of pairs for every type and
every mask is one batched matmul per layer (the VecEnv wrapper does it at every step), over each
mask's own units only. A type's slice of the weights receives gradients only from that type's loss.

Masksembles (Durasov et al., 2021), as in the paper: 4 fixed binary masks over each hidden layer's
units, scale 1.8 (each mask keeps about 58 % of the units, masks overlap at random). In training,
each example goes through one mask (the batch is split across masks); in prediction, every pair goes
through all masks, and their spread is the model's uncertainty. It costs one network where a deep
ensemble of 4 would cost four.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def masksembles_masks(width: int, n_masks: int, scale: float, rng: np.random.Generator) -> np.ndarray:
    """``(n_masks, width)`` binary masks: each keeps ``m`` units of a ``round(m * scale)`` pool,
    drawn independently, with the pool's never-drawn units removed, so exactly ``width`` remain.

    ``m`` is the keep count whose expected surviving width is ``width``; draws are repeated until
    the width is exact (a few tries). Every unit is used by at least one mask.
    """
    if width < n_masks or scale < 1.0:
        raise ValueError(f"masks need width >= n_masks and scale >= 1 (got {width}, {n_masks}, {scale})")
    if n_masks == 1 or scale == 1.0:
        return np.ones((n_masks, width), dtype=np.float32)

    def expected_width(m: int) -> float:
        pool = max(round(m * scale), m)
        return pool * (1.0 - (1.0 - m / pool) ** n_masks)

    keep = min(range(1, width + 1), key=lambda m: abs(expected_width(m) - width))
    for _ in range(10_000):
        pool = max(round(keep * scale), keep)
        masks = np.zeros((n_masks, pool), dtype=np.float32)
        for row in masks:
            row[rng.choice(pool, size=keep, replace=False)] = 1.0
        used = masks.any(axis=0)
        if used.sum() == width:
            return masks[:, used]
        keep += 1 if used.sum() < width else -1  # walk towards the width, then retry
        keep = min(max(keep, 1), width)
    raise RuntimeError(f"could not draw Masksembles masks of width {width}")  # pragma: no cover


@dataclass(frozen=True)
class RewardNetConfig:
    """Shape of every type's reward MLP.

    The paper uses 6 x 256; the default here is 3 x 128: it scores a step for all six types in well
    under a millisecond on one CPU core, which keeps the learner near plain PPO's speed.
    """

    hidden: tuple[int, ...] = (128, 128, 128)
    n_masks: int = 4
    scale: float = 1.8
    seed: int = 0


class MaskedMLP(nn.Module):
    """One feedback type's reward model r(s, a): an MLP whose hidden units are gated by fixed
    Masksembles masks.

    Args:
        input_dim: length of a (state, action) feature vector.
        config: widths, masks and seed.
    """

    def __init__(self, input_dim: int, config: RewardNetConfig = RewardNetConfig()) -> None:
        super().__init__()
        self.input_dim, self.config = input_dim, config
        rng = np.random.default_rng(config.seed)
        widths = [input_dim, *config.hidden, 1]
        with torch.random.fork_rng(devices=[]):  # nn.Linear draws from the global generator: seed a copy
            torch.manual_seed(config.seed)
            self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in itertools.pairwise(widths))
        for i, width in enumerate(config.hidden):
            masks = masksembles_masks(width, config.n_masks, config.scale, rng)
            self.register_buffer(f"mask{i}", torch.from_numpy(masks).unsqueeze(1))  # (M, 1, width)

    @property
    def n_masks(self) -> int:
        return self.config.n_masks

    def masks(self) -> list[torch.Tensor]:
        return [getattr(self, f"mask{i}") for i in range(len(self.config.hidden))]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Rewards ``(M, N)`` of ``x`` ``(M, N, input_dim)``: row ``x[m]`` through mask ``m``."""
        h = x
        for layer, mask in zip(self.layers[:-1], self.masks(), strict=True):
            h = torch.relu(layer(h)) * mask
        return self.layers[-1](h).squeeze(-1)


class TypedRewardNet(nn.Module):
    """Several types' ``MaskedMLP``s stacked into one module for fast scoring: one batched matmul
    per layer scores a batch of pairs with every type and every mask, through each mask's units
    only (built at each publication; not trained).

    Args:
        models: the trained types' models, all of one shape.
    """

    def __init__(self, models: Sequence[MaskedMLP]) -> None:
        super().__init__()
        if not models:
            raise ValueError("TypedRewardNet needs at least one model")
        self.n_types, self.n_masks = len(models), models[0].n_masks
        n_layers = len(models[0].layers)
        with torch.no_grad():
            for i in range(n_layers):
                linears: list[nn.Linear] = [m.layers[i] for m in models]  # type: ignore[misc]
                self.register_buffer(f"w{i}", torch.stack([linear.weight.T for linear in linears]).contiguous())
                self.register_buffer(f"b{i}", torch.stack([linear.bias for linear in linears]).unsqueeze(1).clone())
            for i in range(n_layers - 1):
                self.register_buffer(f"mask{i}", torch.stack([m.masks()[i] for m in models]))  # (T, M, 1, width)
        self.n_layers = n_layers
        self._sliced: list[tuple[torch.Tensor, torch.Tensor]] | None = None
        self._numpy_layers: list[tuple[np.ndarray, np.ndarray]] | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(T, M, B, d)`` -> ``(T, M, B)``: row ``x[t, m]`` through type ``t``'s mask ``m``.

        One ``baddbmm`` per layer over ``(T, M * B, width)``: the weights (``(T, in, out)``) are
        never expanded across masks.
        """
        t, m, b, d = x.shape
        h = x.reshape(t, m * b, d)
        for i in range(self.n_layers):
            h = torch.baddbmm(getattr(self, f"b{i}"), h, getattr(self, f"w{i}"))
            if i < self.n_layers - 1:
                h = (torch.relu(h).view(t, m, b, -1) * getattr(self, f"mask{i}")).view(t, m * b, -1)
        return h.view(t, m, b)

    def predict(self, features: torch.Tensor) -> torch.Tensor:
        """Every type's and mask's reward of each row, ``(B, d)`` -> ``(T, M, B)``.

        Through the mask-sliced weights (``_sliced_layers``): each mask's units only, so a batch
        costs about a third of ``forward``'s multiply-adds with the same result."""
        if self._sliced is None:
            self._sliced = _sliced_layers(self)
        h = features
        for i, (weight, bias) in enumerate(self._sliced):
            h = torch.matmul(h, weight) + bias  # (B, d) @ (T, M, d, k) broadcasts to (T, M, B, k)
            if i < self.n_layers - 1:
                h = torch.relu(h)
        return h.squeeze(-1)

    def predict_few(self, features: np.ndarray) -> np.ndarray:
        """``predict`` in numpy, for the few rows of the agent's per-step scoring: ``(B, d)`` float32
        -> ``(T, M, B)``. numpy's small matmuls cost less than torch's: 0.45-0.75x the time for one to
        four rows of six types beside two grid cells (``bench/results/scoring.md``). The weights are
        copied out at the first call: a stacked net is built at a publication and never trained."""
        if self._numpy_layers is None:
            if self._sliced is None:
                self._sliced = _sliced_layers(self)
            self._numpy_layers = [(w.numpy().copy(), b.numpy().copy()) for w, b in self._sliced]
        h = features
        for i, (weight, bias) in enumerate(self._numpy_layers):
            h = np.matmul(h, weight) + bias
            if i < self.n_layers - 1:
                h = np.maximum(h, 0.0)
        return h[..., 0]


def _sliced_layers(net: TypedRewardNet) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per layer, weights ``(T, M, in, out)`` and biases ``(T, M, 1, out)`` of each type and mask
    cut to the units the mask keeps (~58 % of each hidden layer's, Masksembles' scale 1.8).

    A masked unit's output is zero and so is everything it feeds, so leaving it out gives the same
    rewards with (0.58)^2 of the hidden-to-hidden work (the agent's step of four rows: 0.44x the time,
    ``bench/results/scoring.md``). Masks keep a few units more or fewer from type to type: the
    shorter ones are padded with zero weights and biases, whose units stay at zero through the ReLU.
    """
    with torch.no_grad():
        masks = [getattr(net, f"mask{i}")[:, :, 0, :] for i in range(net.n_layers - 1)]  # (T, M, width)
        kept = [[[torch.nonzero(mask[t, m]).flatten() for m in range(net.n_masks)] for t in range(net.n_types)]
                for mask in masks]  # fmt: skip
        layers = []
        for i in range(net.n_layers):
            weight, bias = getattr(net, f"w{i}"), getattr(net, f"b{i}")  # (T, in, out), (T, 1, out)
            n_in = weight.shape[1] if i == 0 else max(len(k) for row in kept[i - 1] for k in row)
            n_out = 1 if i == net.n_layers - 1 else max(len(k) for row in kept[i] for k in row)
            sliced_weight = torch.zeros(net.n_types, net.n_masks, n_in, n_out)
            sliced_bias = torch.zeros(net.n_types, net.n_masks, 1, n_out)
            for t in range(net.n_types):
                for m in range(net.n_masks):
                    rows = torch.arange(weight.shape[1]) if i == 0 else kept[i - 1][t][m]
                    cols = torch.zeros(1, dtype=torch.long) if i == net.n_layers - 1 else kept[i][t][m]
                    sliced_weight[t, m, : len(rows), : len(cols)] = weight[t][rows][:, cols]
                    sliced_bias[t, m, 0, : len(cols)] = bias[t, 0, cols]
            layers.append((sliced_weight, sliced_bias))
        return layers


class FeatureEncoder:
    """(observation, action) -> the reward models' input: flattened observation and action (one-hot
    for discrete actions), standardised by statistics frozen at each training round.

    Discrete actions that arrive as a mean index (a description's cluster mean) are encoded as the
    two neighbouring one-hots mixed linearly, which is the mean of the members' one-hots when they
    use two adjacent actions and a fair summary otherwise.
    """

    def __init__(self, obs_shape: Sequence[int], action_dim: int, discrete_actions: int | None) -> None:
        self.obs_dim = int(np.prod(obs_shape))
        self.obs_ndim = len(obs_shape)
        self.discrete_actions = discrete_actions
        self.action_dim = discrete_actions if discrete_actions is not None else action_dim
        self.dim = self.obs_dim + self.action_dim
        self.mean = np.zeros(self.dim, dtype=np.float32)
        self.std = np.ones(self.dim, dtype=np.float32)

    def raw(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``(..., *obs_shape)`` and ``(..., act_dim)`` or ``(...,)`` -> ``(..., dim)`` float32, unscaled."""
        obs = np.asarray(observations, dtype=np.float32)
        batch_shape = obs.shape[: obs.ndim - self.obs_ndim]
        obs = obs.reshape(*batch_shape, self.obs_dim)
        act = np.asarray(actions, dtype=np.float32)
        if self.discrete_actions is not None:
            index = np.clip(act.reshape(batch_shape), 0, self.discrete_actions - 1)
            low = np.floor(index).astype(np.int64)
            high = np.minimum(low + 1, self.discrete_actions - 1)
            frac = (index - low)[..., None].astype(np.float32)
            eye = np.eye(self.discrete_actions, dtype=np.float32)
            act = (1 - frac) * eye[low] + frac * eye[high]
        else:
            act = act.reshape(*batch_shape, self.action_dim)
        return np.concatenate([obs, act], axis=-1)

    def fit(self, features: np.ndarray) -> None:
        """Freeze the standardisation at the statistics of ``features`` (``(N, dim)`` raw)."""
        if len(features):
            self.mean = features.mean(axis=0).astype(np.float32)
            self.std = np.maximum(features.std(axis=0), 1e-3).astype(np.float32)

    def __call__(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return ((self.raw(observations, actions) - self.mean) / self.std).astype(np.float32)

    def state(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "std": self.std.copy()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        self.mean, self.std = np.asarray(state["mean"], np.float32), np.asarray(state["std"], np.float32)
