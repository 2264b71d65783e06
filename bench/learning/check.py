"""Does the default mix teach HalfCheetah-v5? The issue's test-sized check, through the grid driver.

Runs (or, after an interruption, resumes) two cells, the true reward and the default mix (or
``--config``, any grid config such as ``mix_gate_agent+shift0``), 300k steps each, side by side,
then checks the mix's final return against half the true reward's
(both as the final policy's deterministic 10-episode return, and as the mean of the last 20
training episodes, the figure the issue was filed with) and that its learned reward ranks held-out
segments the right way round (positive per-segment correlation). Exits 1 if a target is missed.

Run:  python -m bench.learning.check        (about 30 minutes on two cores)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from bench.learning import grid
from bench.learning.report import same_sitting

RESULTS = Path(__file__).resolve().parents[1] / "results" / "learning" / "check_halfcheetah_300k.jsonl"
TARGET_RATIO = 0.5


def verdict(results: Path, env_id: str, seed: int, config: str = "mix") -> tuple[bool, str]:
    """Whether ``config`` met both targets, and a line per figure.

    Raises:
        KeyError: ``results`` holds no record of the true reward or of ``config`` for ``env_id`` and ``seed``.
    """
    records = {}
    for line in results.read_text().splitlines():
        record = json.loads(line)
        if record["env"] == env_id and record["seed"] == seed:
            records[record["config"]] = record
    missing = [name for name in ("true", config) if name not in records]
    if missing:
        raise KeyError(f"{results} holds no {env_id} seed {seed} record of {', '.join(missing)}")
    true, mix = records["true"], records[config]
    lines, met = [], True
    for name, key in (("final policy (deterministic, 10 episodes)", "eval_return_mean"),
                      ("last 20 training episodes", "train_final_return")):  # fmt: skip
        ratio = mix[key] / true[key]
        ok = ratio >= TARGET_RATIO
        met &= ok
        lines.append(f"{name}: {config} {mix[key]:.0f}, true {true[key]:.0f}, ratio {ratio:.2f} "
                     f"({'met' if ok else 'MISSED'}: >= {TARGET_RATIO})")  # fmt: skip
    corr = mix["reward_correlation"].get("segment", 0.0)
    met &= corr > 0
    lines.append(f"held-out per-segment correlation: {corr:.2f} ({'met' if corr > 0 else 'MISSED'}: > 0)")
    together = "side by side" if same_sitting(mix, true) else "in different sittings: not a speed comparison"
    lines.append(f"items per type: {mix['feedback']}; steps/s {config} {mix['steps_per_s']:.0f}, "
                 f"true {true['steps_per_s']:.0f} ({together})")  # fmt: skip
    return met, "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.learning.check", description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--results", type=Path, default=RESULTS)
    p.add_argument("--runs-dir", type=Path, default=Path("runs/check"))
    p.add_argument("--config", default="mix", help="the learned config checked against the true reward")
    args = p.parse_args(argv)
    env_id = "HalfCheetah-v5"
    code = grid.main([
        "--envs", env_id, "--configs", f"true,{args.config}", "--seeds", str(args.seed), "--timesteps", "300000",
        "--budget", "1500", "--parallel", "2", "--runs-dir", str(args.runs_dir), "--results", str(args.results),
    ])  # fmt: skip
    if code != 0:
        return code
    met, text = verdict(args.results, env_id, args.seed, args.config)
    print(text)
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
