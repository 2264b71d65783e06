"""What an answered item says, as plain values: the ``labels`` table of the query log and the
export's per-type tables are made of these (the arrays of a reply stay in its bytes and the export)."""

from __future__ import annotations

from dataclasses import dataclass

from protocol import Correction, Description, DescriptivePreference, Preference, Reply, Segment
from protocol.kinds import answered_items


@dataclass(frozen=True)
class ItemLabel:
    """One answered item's label as plain values; None where its type has no such label.

    Attributes:
        item: its index in the query.
        skipped: the answerer skipped it ("can't tell"): every label is None.
        rating: 1 (worst) to 10 (best) (ratings).
        preference: which side is better (comparisons, descriptive preferences).
        found: whether better behaviour was shown (corrections).
        steps: steps of the behaviour shown (demonstrations, corrections that found some).
        reward: the judged per-step reward of the described region (descriptions); of what a
            descriptive preference compared first: the first region, or the first cluster it names.
        second_reward: the judged per-step reward of the second region or named cluster
            (descriptive preferences).
    """

    item: int
    skipped: bool
    rating: int | None = None
    preference: Preference | None = None
    found: bool | None = None
    steps: int | None = None
    reward: float | None = None
    second_reward: float | None = None


def item_labels(reply: Reply) -> list[ItemLabel]:
    """The label of each of a reply's items, in query order."""
    return [
        ItemLabel(item, skipped=True) if answer is None else _label(item, answer)
        for item, answer in enumerate(answered_items(reply))
    ]


def _label(item: int, answer: object) -> ItemLabel:
    match answer:  # the one item class of each reply type (protocol.messages)
        case Preference():
            return ItemLabel(item, False, preference=answer)
        case int():
            return ItemLabel(item, False, rating=answer)
        case Segment():
            return ItemLabel(item, False, steps=len(answer))
        case Correction():
            steps = None if answer.segment is None else len(answer.segment)
            return ItemLabel(item, False, found=answer.found, steps=steps)
        case Description():
            return ItemLabel(item, False, reward=answer.reward)
        case DescriptivePreference():
            first, second = answer.rewards  # what the preference compared: regions, or the named clusters
            return ItemLabel(item, False, preference=answer.preference, reward=first, second_reward=second)
    raise TypeError(f"item {item}: no label for a {type(answer).__name__}")
