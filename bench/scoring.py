"""What the agent's per-step reward scoring costs, torch against numpy, by batch size.

The learner scores every env step with the stacked reward models of every trained type
(``RewardSnapshot.predict``): one row per env. This times the stacked net's torch ``predict`` and
numpy ``predict_few`` on the same rows, each through the mask-sliced weights (today's) and through
every unit with the masks multiplied in (as before, ``forward`` and ``_every_unit_numpy``),
alternating in rounds so that all see the same machine, and the whole per-step ``JointReward``
call as the agent makes it (its means over masks and rows as sums over counts, today's, and through
``ndarray.mean``, before), and, as a bound, the models over a whole PPO rollout's rows at once. Six
types, four masks, 3 x 128 (the defaults), HalfCheetah's 17 + 6 features.

Run:  python -m bench.scoring   (writes bench/results/scoring.md)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "scoring.md"
BATCHES = (1, 4, 8, 16, 64, 256)
ROLLOUT_STEPS = 2048
"""Steps per env of a PPO rollout (SB3's default ``n_steps``, Hopper-v5's learner)."""
ROLLOUT_CHUNK = 2048
"""Rows per torch call when a rollout is scored at once (8,192 rows in one call would hold ~60 MB a layer)."""


def per_call_ms(call: Callable[[], object], seconds: float) -> float:
    """Mean milliseconds of ``call`` over about ``seconds`` of calls."""
    call()
    calls, started = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - started) < seconds:
        call()
        calls += 1
    return elapsed / calls * 1e3


def _every_unit_numpy(net: Any, features: np.ndarray) -> np.ndarray:
    """The numpy scoring before the mask-sliced weights: every unit computed, then masked (the
    first layer once per type, its input being the same for every mask)."""
    t, m, b = net.n_types, net.n_masks, len(features)
    hidden = net.n_layers - 1
    layers = [(getattr(net, f"w{i}").numpy(), getattr(net, f"b{i}").numpy(),
               getattr(net, f"mask{i}").numpy() if i < hidden else None) for i in range(net.n_layers)]  # fmt: skip
    (w0, b0, mask0), *rest = layers
    h = np.maximum(np.matmul(features, w0) + b0, 0.0)
    h = (h[:, None] * mask0).reshape(t, m * b, -1)
    for weight, bias, mask in rest:
        h = np.matmul(h, weight) + bias
        if mask is not None:
            h = (np.maximum(h, 0.0).reshape(t, m, b, -1) * mask).reshape(t, m * b, -1)
    return h.reshape(t, m, b)


def main(argv: Sequence[str] | None = None) -> int:
    import torch

    from learner_client.config import Combination
    from learner_client.reward import joint as joint_module
    from learner_client.reward.joint import JointReward, RewardSnapshot
    from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
    from protocol import FeedbackType

    p = argparse.ArgumentParser(prog="python -m bench.scoring", description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--seconds", type=float, default=0.5, help="per measurement")
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--note", default="", help="what else ran on the machine, for the results file")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # as in the agent's process
    obs_dim, act_dim = 17, 6
    encoder = FeatureEncoder((obs_dim,), act_dim, None)
    net = TypedRewardNet([MaskedMLP(encoder.dim, RewardNetConfig(seed=i)) for i in range(6)]).eval()
    rng = np.random.default_rng(0)
    features = {b: rng.standard_normal((b, encoder.dim)).astype(np.float32) for b in BATCHES}
    for x in features.values():  # the four paths are one function
        with torch.inference_mode():
            expected = net.predict(torch.from_numpy(x)).numpy()
            every_unit = net.forward(torch.from_numpy(x).expand(net.n_types, net.n_masks, *x.shape)).numpy()
        np.testing.assert_allclose(net.predict_few(x), expected, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(every_unit, expected, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(_every_unit_numpy(net, x), expected, rtol=1e-4, atol=1e-5)

    def torch_predict(x: np.ndarray) -> Callable[[], object]:
        def call() -> object:
            with torch.inference_mode():
                return net.predict(torch.from_numpy(x)).numpy()

        return call

    def torch_every_unit(x: np.ndarray) -> Callable[[], object]:
        def call() -> object:
            with torch.inference_mode():
                return net.forward(torch.from_numpy(x).expand(net.n_types, net.n_masks, *x.shape)).numpy()

        return call

    def numpy_predict(x: np.ndarray) -> Callable[[], object]:
        return lambda: net.predict_few(x)

    def numpy_every_unit(x: np.ndarray) -> Callable[[], object]:
        return lambda: _every_unit_numpy(net, x)

    joint = JointReward(Combination.INVERSE_VARIANCE, gate_power=4.0)
    snapshot = RewardSnapshot(1, net, encoder, tuple(FeedbackType), gates=(0.9, 0.5, 0.3, 0.8, 0.7, 0.2))
    joint.publish(snapshot, rng.standard_normal((256, obs_dim)), rng.standard_normal((256, act_dim)))
    step_obs, step_act = rng.standard_normal((4, obs_dim)), rng.standard_normal((4, act_dim))  # the recipes' 4 envs

    def joint_step(few_rows: int, mean_over: Callable[[np.ndarray, int], np.ndarray]) -> Callable[[], object]:
        def call() -> object:
            joint_module.FEW_ROWS = few_rows  # 0: every batch through torch, as before numpy's path
            joint_module.mean_over = mean_over  # ndarray.mean: as before the sums over counts
            try:
                return joint(step_obs, step_act)
            finally:
                joint_module.FEW_ROWS, joint_module.mean_over = default_few_rows, default_mean_over

        return call

    def ndarray_mean(values: np.ndarray, axis: int) -> np.ndarray:
        return values.mean(axis=axis)

    default_few_rows, default_mean_over = joint_module.FEW_ROWS, joint_module.mean_over

    def scored_with(mean_over: Callable[[np.ndarray, int], np.ndarray]) -> np.ndarray:
        joint_module.mean_over = mean_over
        try:
            return joint(step_obs, step_act, update=False)
        finally:
            joint_module.mean_over = default_mean_over

    np.testing.assert_array_equal(scored_with(ndarray_mean), scored_with(default_mean_over))  # bit for bit

    # The bound of scoring a PPO rollout at its end (2,048 steps of 4 envs) instead of step by step: the models
    # over all its rows at once (through torch, in chunks of 2,048 rows), per step, bookkeeping left out.
    rollout_obs = rng.standard_normal((ROLLOUT_STEPS * len(step_obs), obs_dim))
    rollout_act = rng.standard_normal((ROLLOUT_STEPS * len(step_obs), act_dim))

    def rollout_models() -> object:
        return [
            snapshot.predict(rollout_obs[i : i + ROLLOUT_CHUNK], rollout_act[i : i + ROLLOUT_CHUNK])
            for i in range(0, len(rollout_obs), ROLLOUT_CHUNK)
        ]

    times: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for b, x in features.items():
            times.setdefault(f"torch/{b}", []).append(per_call_ms(torch_predict(x), args.seconds))
            times.setdefault(f"torch_all/{b}", []).append(per_call_ms(torch_every_unit(x), args.seconds))
            times.setdefault(f"numpy/{b}", []).append(per_call_ms(numpy_predict(x), args.seconds))
            times.setdefault(f"numpy_all/{b}", []).append(per_call_ms(numpy_every_unit(x), args.seconds))
        times.setdefault("joint/torch", []).append(per_call_ms(joint_step(0, ndarray_mean), args.seconds))
        times.setdefault("joint/mean", []).append(per_call_ms(joint_step(default_few_rows, ndarray_mean), args.seconds))
        times.setdefault("joint/numpy", []).append(per_call_ms(joint_step(default_few_rows, default_mean_over),
                                                               args.seconds))  # fmt: skip
        times.setdefault("joint/rollout", []).append(per_call_ms(rollout_models, args.seconds) / ROLLOUT_STEPS)
    median = {k: statistics.median(v) for k, v in times.items()}
    lines = [
        "# Per-step reward scoring: torch against numpy",
        "",
        f"`python -m bench.scoring --rounds {args.rounds} --seconds {args.seconds}` (median over rounds, the",
        "paths alternating). Six types x four masks, 3 x 128, 23 features, one torch thread. Sliced: each",
        "mask's units only (today's); every unit: all computed, then masked (before).",
        "",
        "| rows | torch sliced ms | torch every unit ms | sliced / every unit | numpy sliced ms | "
        "numpy every unit ms | sliced / every unit | numpy / torch (sliced) |",
        "|---|---|---|---|---|---|---|---|",
        *(
            f"| {b} | {median[f'torch/{b}']:.3f} | {median[f'torch_all/{b}']:.3f} | "
            f"{median[f'torch/{b}'] / median[f'torch_all/{b}']:.2f} | {median[f'numpy/{b}']:.3f} | "
            f"{median[f'numpy_all/{b}']:.3f} | {median[f'numpy/{b}'] / median[f'numpy_all/{b}']:.2f} | "
            f"{median[f'numpy/{b}'] / median[f'torch/{b}']:.2f} |"
            for b in BATCHES
        ),
        "",
        "The whole per-step `JointReward` call of the agent (4 envs, inverse-variance, gated): "
        f"{median['joint/torch']:.3f} ms through torch, {median['joint/mean']:.3f} ms through numpy with "
        f"`ndarray.mean`, {median['joint/numpy']:.3f} ms now, numpy with sums over counts (`mean_over`; "
        f"{median['joint/numpy'] / median['joint/torch']:.2f}x torch's, "
        f"{median['joint/numpy'] / median['joint/mean']:.2f}x `ndarray.mean`'s).",
        "",
        "Scored at the rollout's end instead (PPO's 2,048 steps of 4 envs, 8,192 rows through the models at once, "
        f"in torch): {median['joint/rollout']:.3f} ms of the models' work per step, bookkeeping left out, "
        f"{median['joint/rollout'] / median['joint/numpy']:.2f}x the per-step call's whole time: the models' "
        "multiply-adds, not the calls' overhead, are most of a step's scoring.",
        *(["", args.note] if args.note else []),
        "",
    ]
    text = "\n".join(lines)
    print(text)
    args.results.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
