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
    # The 500k mix collapsed once the chooser turned to corrections of a good agent (diagnosis.md).
    "mix_no_correction": ["--types", ",".join(t for t in FeedbackType if t != "correction")],
    # H3/H4: demonstrations and corrections passed their own items while ranking the agent backwards.
    "mix_gate_others": ["--types", "all", "--gate-on-others-only"],
    "mix_round_robin_gate_others": ["--types", "all", "--type-choice", "round_robin", "--gate-on-others-only"],
    # H6: the early phase, when no type's model ranks the agent yet: front-load the budget.
    "mix_decreasing": ["--types", "all", "--schedule", "decreasing"],
    # H7: every failing early phase had one type validated far above the rest (demonstrations, ~0.8):
    # give the best-validated types most of the say.
    "mix_gate4": ["--types", "all", "--gate-power", "4"],
    "mix_gate4_decreasing": ["--types", "all", "--gate-power", "4", "--schedule", "decreasing"],
}
"""Defaults everywhere else: PPO with the environment's expert recipe, the uncertainty type choice,
disagreement segment choice, inverse-variance combination."""

PEER = "peer"
"""imitation's PreferenceComparisons (``peer.py``): comparisons only, the learner's budget and PPO."""

MODIFIERS: dict[str, list[str]] = {
    "shift0": ["--reward-shift", "0"],
}


def config_args(name: str) -> list[str]:
    """The options of ``name`` (``KeyError`` naming the known configs and modifiers)."""
    base, *modifiers = name.split("+")
    if base == PEER:
        if modifiers:
            raise KeyError(f"the peer takes no modifiers, got {name!r}")
        return []
    if base not in CONFIGS:
        raise KeyError(f"unknown config {base!r}; known: {', '.join([*CONFIGS, PEER])}")
    unknown = [m for m in modifiers if m not in MODIFIERS]
    if unknown:
        raise KeyError(f"unknown modifier {unknown[0]!r} in {name!r}; known: {', '.join(MODIFIERS)}")
    return [*CONFIGS[base], *(arg for m in modifiers for arg in MODIFIERS[m])]


def is_learned(name: str) -> bool:
    """Whether the config learns its reward from feedback."""
    return name.split("+")[0] != "true"


def needs_oracle(name: str) -> bool:
    """Whether the config asks this project's oracle (the peer makes its own labels)."""
    return is_learned(name) and name != PEER
