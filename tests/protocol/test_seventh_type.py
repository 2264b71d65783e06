"""A seventh feedback type, defined here only (a ranking of segments), to show what a new type must
touch: its messages, one row of the kinds table, one answer codec, and one entry in each product's
registry. Everything else (query codec, item counts, pair and acting sets) follows from the row."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import msgpack
import pytest

from labelling_server.views import VIEWS
from learner_client.reward.labels import LABELLERS
from oracle_server.oracle import HANDLERS
from protocol import KINDS, Asked, Kind, Segment, Training, codec
from protocol.kinds import acting_types, answered_items, asked_items, kind_of, pair_types
from protocol.messages import _check_items, _Query, _Reply
from tests.support.messages import Make


class ToyType(StrEnum):
    RANKING = "ranking"


@dataclass(frozen=True)
class RankingQuery(_Query):
    """Rank the segments from best (0) to worst."""

    segments: tuple[Segment, ...]
    feedback_type = ToyType.RANKING

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_items("segments", self.segments, Segment)


@dataclass(frozen=True)
class RankingReply(_Reply):
    ranks: tuple[int | None, ...]
    feedback_type = ToyType.RANKING


RANKING = Kind(ToyType.RANKING, RankingQuery, RankingReply, Asked.SEGMENT, "ranks",  # type: ignore[arg-type]
               acting=False, training=Training.REGRESSION)  # fmt: skip
"""Place 1 of the protocol: its row in the kinds table (with place 0, its two message classes)."""
TABLE = {**KINDS, ToyType.RANKING: RANKING}


def test_its_query_codec_and_item_counts_follow_from_its_row() -> None:
    answered = {**codec._ANSWERED_CODECS, ToyType.RANKING: (lambda r: r, lambda r: r)}  # place 2: its answer codec
    codecs = codec.build_codecs(TABLE.values(), answered)
    query = RankingQuery("rank-1", "Hopper-v5", (Make.segment(), Make.segment(seed=1)))
    _, (encode, decode, fields) = codecs["ranking.query"]
    wire = msgpack.unpackb(msgpack.packb(encode(query), use_bin_type=True), raw=False)
    again = decode(wire)
    assert set(wire) == fields and len(again.segments) == 2 and again.query_id == "rank-1"
    reply = RankingReply("rank-1", "toy", (1, 0))
    _, (encode_reply, decode_reply, _) = codecs["ranking.reply"]
    assert decode_reply(encode_reply(reply)) == reply
    assert kind_of(query, TABLE) is RANKING and len(asked_items(query, TABLE)) == 2
    assert answered_items(reply, TABLE) == (1, 0)
    assert ToyType.RANKING not in pair_types(TABLE) and ToyType.RANKING not in acting_types(TABLE)
    assert RANKING.segments_per_item == 1 and RANKING.query_kind == "ranking.query"


def test_without_an_answer_codec_the_codec_says_where_to_add_it() -> None:
    with pytest.raises(KeyError, match=r"no answer codec for ranking: add one to codec\._ANSWERED_CODECS"):
        codec.build_codecs(TABLE.values(), codec._ANSWERED_CODECS)


def test_each_product_registry_is_the_one_place_it_must_be_added() -> None:
    """The three other places: the oracle's handler, the learner's labeller, the people's view (and
    the page's view in static/label.js). Each product's exhaustiveness test fails until it is there."""
    registries = {"oracle_server/oracle.py HANDLERS": HANDLERS, "learner_client/reward/labels.py LABELLERS": LABELLERS,
                  "labelling_server/views.py VIEWS": VIEWS}  # fmt: skip
    missing = sorted(where for where, registry in registries.items() if set(registry) != set(TABLE))
    assert missing == sorted(registries)
    assert all(set(registry) == set(KINDS) for registry in registries.values()), "the six are all there"
