"""The reward configurations of the learning grid, as ``learner-client`` options.

A config name may carry ``+modifiers``: ``mix+shift0`` is the mix without the survival shift, so a
reader sees what the learned reward does on its own in environments that end on failure.
"""

from __future__ import annotations

from protocol import FeedbackType

CONFIGS: dict[str, list[str]] = {
    "true": ["--reward", "true"],
    **{t.value: ["--types", t.value] for t in FeedbackType},
    "mix": ["--types", "all"],
    "mix_mean": ["--types", "all", "--combination", "mean"],
    "mix_round_robin": ["--types", "all", "--type-choice", "round_robin"],
    "mix_no_descriptive_preference": ["--types", ",".join(t for t in FeedbackType if t != "descriptive_preference")],
}
"""Defaults everywhere else: PPO with the environment's expert recipe, the uncertainty type choice,
disagreement segment choice, inverse-variance combination."""

MODIFIERS: dict[str, list[str]] = {
    "shift0": ["--reward-shift", "0"],
}


def config_args(name: str) -> list[str]:
    """The options of ``name`` (``KeyError`` naming the known configs and modifiers)."""
    base, *modifiers = name.split("+")
    if base not in CONFIGS:
        raise KeyError(f"unknown config {base!r}; known: {', '.join(CONFIGS)}")
    unknown = [m for m in modifiers if m not in MODIFIERS]
    if unknown:
        raise KeyError(f"unknown modifier {unknown[0]!r} in {name!r}; known: {', '.join(MODIFIERS)}")
    return [*CONFIGS[base], *(arg for m in modifiers for arg in MODIFIERS[m])]


def is_learned(name: str) -> bool:
    """Whether the config learns its reward (and so needs an oracle)."""
    return name.split("+")[0] != "true"
