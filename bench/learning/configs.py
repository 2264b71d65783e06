"""The reward configurations of the learning grid, as ``learner-client`` options.

A config name may carry ``+modifiers``: ``mix+shift0`` is the mix without the survival shift, so a
reader sees what the learned reward does on its own in environments that end on failure. A modifier
may instead change the cell's oracle: ``comparison+noties`` asks an oracle that never says "equal".
"""

from __future__ import annotations

from protocol import FeedbackType
from protocol.kinds import AGENT_SEGMENT_TYPES

BEFORE_H9I = ["--no-type-progress"]
"""The learner's default until H9i (``diagnosis.md``): the type chooser without each type's progress. The configs
that ran before it pin it, so that their commands still reproduce what they measured."""

BEFORE_H9G = ["--gate-types", "all", "--reward-clip", *BEFORE_H9I]
"""The learner's defaults until H9g (``diagnosis.md``): gates measured on every type's items, the survival shift
clipped at 0. The configs of the diagnosis and the grid's cells before it ran with them (its single types as
``<type>+clip``, ``clip`` being all they change there)."""

BEFORE_H7 = [*BEFORE_H9G, "--gate-power", "1", "--schedule", "uniform"]
"""The learner's defaults until H7: the diagnosis configs below ran with them, and pin them so that their commands
still reproduce what they measured."""

CONFIGS: dict[str, list[str]] = {
    "true": ["--reward", "true"],
    **{t.value: ["--types", t.value] for t in FeedbackType},
    # The learner's defaults: uncertainty type choice weighed by each type's progress, inverse variance, gates to the
    # power 4 measured on the items about the agent's own segments, a front-loaded schedule, the survival shift
    # unclipped.
    "mix": ["--types", "all"],
    "mix_mean": ["--types", "all", "--combination", "mean"],
    # The grid's mix cells from H9g until H9i.
    "mix_before_h9i": ["--types", "all", *BEFORE_H9I],
    # The grid's mix cells until H9g.
    "mix_before_h9g": ["--types", "all", *BEFORE_H9G],
    "mix_mean_before_h9g": ["--types", "all", "--combination", "mean", *BEFORE_H9G],
    # The diagnosis (H0-H7), each on the defaults of its time.
    "mix_before_h7": ["--types", "all", *BEFORE_H7],
    "mix_round_robin": ["--types", "all", "--type-choice", "round_robin", *BEFORE_H7],
    "mix_no_descriptive_preference": [
        "--types",
        ",".join(t for t in FeedbackType if t != "descriptive_preference"),
        *BEFORE_H7,
    ],
    # The 500k mix collapsed once the chooser turned to corrections of a good agent (diagnosis.md).
    "mix_no_correction": ["--types", ",".join(t for t in FeedbackType if t != "correction"), *BEFORE_H7],
    # H3/H4: demonstrations and corrections passed their own items while ranking the agent backwards.
    "mix_gate_others": ["--types", "all", "--gate-on-others-only", *BEFORE_H7],
    "mix_round_robin_gate_others": [
        "--types",
        "all",
        "--type-choice",
        "round_robin",
        "--gate-on-others-only",
        *BEFORE_H7,
    ],
    # H6: the early phase, when no type's model ranks the agent yet: front-load the budget.
    "mix_decreasing": ["--types", "all", "--gate-power", "1", "--schedule", "decreasing", *BEFORE_H9G],
    # H7: every failing early phase had one type validated far above the rest (demonstrations, ~0.8):
    # give the best-validated types most of the say. With the front-loaded schedule: the default from H7 on.
    "mix_gate4": ["--types", "all", "--gate-power", "4", "--schedule", "uniform", *BEFORE_H9G],
    "mix_gate4_decreasing": ["--types", "all", "--gate-power", "4", "--schedule", "decreasing", *BEFORE_H9G],
    # H9: the mix asked descriptions, the best type alone, only their first 8 items on two seeds of
    # three: its gate stayed low because it was not asked. Each trained type keeps 5 % of the items.
    "mix_floor": ["--types", "all", "--type-floor", "0.05", *BEFORE_H9G],
    # H9b: what descriptions alone have is the budget? One answered description trains one item per
    # cluster its segment covers (~20): the chooser's score counts that yield per asked item.
    "mix_yield": ["--types", "all", "--type-yield", *BEFORE_H9G],
    # H9c: with the budget to descriptions the mix still lost its early phase to corrections and
    # demonstrations, which validate on their own kind of feedback: H5's gates under today's defaults.
    "mix_gate_others_h7": ["--types", "all", "--gate-on-others-only", *BEFORE_H9G],
    # H9d: demonstrations teach fastest early and plateau, descriptions climb longest. The default
    # mix for the first 20 % of the steps (half the budget), then descriptions only: the bound of
    # what moving the budget between types can give.
    "mix_then_description": ["--types", "all", "--type-phases", "0.2:description", *BEFORE_H9G],
    # H9e: demonstrations and corrections validate on expert-against-agent items (their own and each
    # other's) while ranking the agent's own segments backwards early on (H3, H4, H9b): measure every
    # gate on the four types whose items are about the agent's own segments. With the clip of its time; H9g's
    # mix_gate_agent+noclip is the default mix of H9g-H9h (mix_before_h9i).
    "mix_gate_agent": ["--types", "all", "--gate-types", ",".join(AGENT_SEGMENT_TYPES), "--reward-clip", *BEFORE_H9I],
    # H9h: on Walker2d-v5 the mix runs that gave demonstrations and corrections more than their first items
    # ended lower (19 runs of every gate setting: median 872 against 1,391). That default mix without those two types.
    "mix_agent_types": ["--types", ",".join(AGENT_SEGMENT_TYPES), *BEFORE_H9I],
    # H9i: keep all six, but weigh each type by how far its uncertainty fell while it was asked (measured on
    # fixed segments): a type whose answers do not lower it, as corrections' did not there, stops taking the budget.
    # Today's default mix since; its cells are also recorded as mix.
    "mix_progress": ["--types", "all", "--type-progress"],
}
"""Defaults everywhere else: PPO with the environment's expert recipe, disagreement segment choice."""

PEER = "peer"
"""imitation's PreferenceComparisons (``peer.py``): comparisons only, the learner's budget and PPO."""

MODIFIERS: dict[str, list[str]] = {
    "shift0": ["--reward-shift", "0"],
    # H9g: the survival shift without its clip at 0 (on HalfCheetah-v5, which never ends an episode,
    # the same as no shift: the clip is all the shift changes there). The default since; "clip" puts it back.
    "noclip": ["--no-reward-clip"],
    "clip": ["--reward-clip"],
    # H8: disagreement picks the pairs whose preference the masks doubt most, which are near-ties,
    # and the paper's teacher answers near-ties "equal"; the peer's fragments are random.
    "random_segments": ["--segment-choice", "random"],
    # H9j: on Walker2d-v5 ratings alone beat every other single type, and the mix asks them their first 8-16 items
    # (a model of 8 items validates at 0.05-0.10, so the chooser never asks again): each trained type keeps 5 %
    # of the items (H9's floor, on today's defaults), so every type earns the gate it would have.
    "floor": ["--type-floor", "0.05"],
    # H9k: the survival shift learnt from the answers about segments cut short by a fall (reward/level.py), in
    # place of the fixed 2 std: the evidence without a hand-set constant. As it ran: fitted from the first snapshot,
    # 0 until identified (its records' args predate both flags).
    "learnshift": ["--learn-shift", "--no-shift-after-termination", "--reward-shift", "0"],
    # H9l: the same, fitted only once an episode has been seen to end by termination: on HalfCheetah-v5, which never
    # ends one, H9k's level came from descriptions alone and drifted 1.3-3.3 std between snapshots. As it ran: 0
    # until identified, so 0 throughout on HalfCheetah-v5.
    "termshift": ["--learn-shift", "--reward-shift", "0"],
    # H9l's candidate: the fixed shift until the answers identify the level after a fall, then the learnt level. On
    # HalfCheetah-v5 it pays the fixed 2 throughout, exactly as the default does.
    "fallshift": ["--learn-shift"],
}
"""Modifiers of the learner's options."""

ORACLE_MODIFIERS: dict[str, list[str]] = {
    # The paper's comparisons are "equal" for pairs closer than 10 % of the return std; imitation's
    # synthetic teacher (the peer's) never says so. Without ties, the comparison-vs-peer gap is the
    # learners' alone (diagnosis.md, H8).
    "noties": ["--equal-fraction", "0"],
    # H8's candidate fix: "equal" against the std of the segments compared (the authors' generator's
    # tolerance), not the calibration's, which spans experts of every quality.
    "tiewindow": ["--tie-window", "1000"],
}
"""Modifiers of the cell's ``oracle-server`` options (a diagnosis: the answers are no longer the paper's)."""


def config_args(name: str) -> list[str]:
    """The options of ``name`` (``KeyError`` naming the known configs and modifiers)."""
    base, *modifiers = name.split("+")
    if base == PEER:
        if modifiers:
            raise KeyError(f"the peer takes no modifiers, got {name!r}")
        return []
    if base not in CONFIGS:
        raise KeyError(f"unknown config {base!r}; known: {', '.join([*CONFIGS, PEER])}")
    unknown = [m for m in modifiers if m not in MODIFIERS and m not in ORACLE_MODIFIERS]
    if unknown:
        known = ", ".join([*MODIFIERS, *ORACLE_MODIFIERS])
        raise KeyError(f"unknown modifier {unknown[0]!r} in {name!r}; known: {known}")
    return [*CONFIGS[base], *(arg for m in modifiers for arg in MODIFIERS.get(m, []))]


def oracle_args(name: str) -> list[str]:
    """The ``oracle-server`` options ``name``'s modifiers add (``KeyError`` as ``config_args``)."""
    config_args(name)
    return [arg for m in name.split("+")[1:] for arg in ORACLE_MODIFIERS.get(m, [])]


def is_learned(name: str) -> bool:
    """Whether the config learns its reward from feedback."""
    return name.split("+")[0] != "true"


def needs_oracle(name: str) -> bool:
    """Whether the config asks this project's oracle (the peer makes its own labels)."""
    return is_learned(name) and name != PEER
