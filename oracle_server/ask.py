"""``oracle-ask``: ask a running answerer for feedback by hand, one query of each type.

It plays a few random steps in its own copy of the environment, cuts two segments (A and B) with
their start-state snapshots, sends one query per type (or of ``--types``; all at once with
``--parallel``, as people answer them in any order) and prints the answers in words: first the
segments' true returns (it plays them in its own simulator, discounted with the answerer's gamma)
and the rating scale (the answerer's bins, from its status), then what each answer means ("A:
rating 3 of 10: return 41.2 in bin [38.0, 52.1)", "the first is better", "the expert's return 812.4
beats the segment's 41.2", "none better found").
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence

import numpy as np
import zenoh

from network.asker import FeedbackClient
from network.server_cli import add_zenoh_arguments
from network.trust import TrustedAnswerers
from network.zenoh_config import endpoints_or_default, zenoh_config
from protocol import (
    ComparisonQuery,
    Correction,
    CorrectionQuery,
    DemonstrationQuery,
    Description,
    DescriptionQuery,
    DescriptivePreference,
    DescriptivePreferenceQuery,
    ErrorReply,
    FeedbackType,
    Preference,
    Query,
    RatingQuery,
    Reply,
    Segment,
)
from protocol.kinds import KINDS
from simulation.segments import discounted_return, random_segments
from simulation.simulators import Simulator, make_simulator

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where an oracle listens unless told otherwise."""


def one_query_per_type(env_id: str, segments: Sequence[Segment], prefix: str) -> list[Query]:
    """One query of each of the six types about ``segments`` (at least two)."""
    a, b = segments[0], segments[1]
    ids = (f"{prefix}-{t.value}" for t in FeedbackType)
    return [
        RatingQuery(next(ids), env_id, segments=(a, b)),
        ComparisonQuery(next(ids), env_id, pairs=((a, b),)),
        DemonstrationQuery(next(ids), env_id, starts=(a.start,), horizon=len(a)),
        CorrectionQuery(next(ids), env_id, segments=(a,)),
        DescriptionQuery(next(ids), env_id, segments=(a,)),
        DescriptivePreferenceQuery(next(ids), env_id, pairs=((a, b),)),
    ]


SEGMENT_NAMES = ("A", "B")
"""What the answers call the two segments asked about."""
DEFAULT_GAMMA = 0.99
"""The discount of returns when the answerer's status gives none."""

SegmentValue = Callable[[Segment], np.ndarray]
"""The true rewards ``(T,)`` of a segment's actions played from its start (a demonstration's or a
correction's too: they are played, not replayed, so noisy observations do not matter)."""


def played_rewards(sim: Simulator, segment: Segment) -> np.ndarray:
    """The true rewards ``(T,)`` of ``segment``'s actions from its start in ``sim`` (fewer if the
    episode ends first)."""
    sim.restore(segment.start)
    rewards = []
    for action in segment.actions:
        _, reward, terminated, truncated = sim.step(action)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.asarray(rewards, dtype=np.float64)


def _number(value: float) -> str:
    return f"{value:.2f}" if abs(value) < 100 else f"{value:,.1f}"


class AnswerExplainer:
    """Says what each answer means, with the true returns of the segments asked about and the
    answerer's rating scale.

    Args:
        segments: the segments the queries ask about (``one_query_per_type``'s), named A, B.
        rewards: their true rewards.
        gamma: the discount of returns (the answerer's, from its status).
        edges: the answerer's rating bins (``rating_edges`` of its status: 11 edges of 10 bins of
            the discounted return), or None (it gives none: people rate).
        played: the true rewards of a segment an answer gives back (demonstrations, corrections).
    """

    def __init__(
        self,
        segments: Sequence[Segment],
        rewards: Sequence[np.ndarray],
        gamma: float,
        edges: Sequence[float] | None,
        played: SegmentValue,
    ) -> None:
        self.segments, self.rewards, self.gamma, self.played = list(segments), list(rewards), gamma, played
        self.edges = None if edges is None or len(edges) < 2 else [float(e) for e in edges]
        self.returns = [discounted_return(r, gamma) for r in self.rewards]

    # -- what was asked ------------------------------------------------------------------------
    def header(self) -> list[str]:
        """The segments' true returns, and the rating scale."""
        segments = "; ".join(
            f"segment {name}: {len(s)} steps, true return {_number(v)}"
            for name, s, v in zip(SEGMENT_NAMES, self.segments, self.returns, strict=False)
        )
        lines = [f"{segments} (discounted, gamma {self.gamma:g})"]
        if self.edges is None:
            lines.append("rating scale: 1-10 (this answerer publishes no rating bins)")
        else:
            shown = ", ".join(_number(e) for e in self.edges)
            lines.append(
                f"rating scale: 1-{len(self.edges) - 1}, equal bins of the discounted return from "
                f"{_number(self.edges[0])} to {_number(self.edges[-1])} (returns outside count as the end bins); "
                f"edges {shown} (the bins follow the returns the answerer is asked about)"
            )
        return lines

    def _index(self, segment: Segment) -> int:
        """Which of the segments asked about this is (by identity, else by its steps: segments hold arrays)."""
        for i, asked in enumerate(self.segments):
            if asked is segment:
                return i
        for i, asked in enumerate(self.segments):
            if np.array_equal(asked.observations, segment.observations) and np.array_equal(
                asked.actions, segment.actions
            ):
                return i
        raise ValueError("a segment that was not asked about")

    def _name(self, segment: Segment) -> str:
        return SEGMENT_NAMES[self._index(segment)]

    def _return_of(self, segment: Segment) -> float:
        return self.returns[self._index(segment)]

    def _bin(self, value: float) -> tuple[int, str]:
        """The bin (1-based) of a return, and the bin in words."""
        assert self.edges is not None
        n = len(self.edges) - 1
        inner = self.edges[1:-1]
        index = int(np.clip(np.searchsorted(inner, value, side="right") + 1, 1, n))
        low, high = self.edges[index - 1], self.edges[index]
        where = f"in bin [{_number(low)}, {_number(high)})"
        if value < self.edges[0]:
            where = f"below the scale, so bin 1 [{_number(low)}, {_number(high)})"
        elif value > self.edges[-1]:
            where = f"above the scale, so bin {n} [{_number(low)}, {_number(high)})"
        return index, where

    # -- what was answered ---------------------------------------------------------------------
    def explain(self, query: Query, reply: Reply | ErrorReply) -> str:
        """The answer to ``query`` in words, with what it means: one phrase per item, by its type's
        row of the kinds table (the query's items field and the reply's)."""
        if isinstance(reply, ErrorReply):
            return f"error {reply.code.value}: {reply.message}"
        kind = KINDS[query.feedback_type]
        if not isinstance(reply, kind.reply):
            return f"an answer of {type(reply).__name__} to a {query.feedback_type.value} query"
        phrase = getattr(self, f"_{query.feedback_type.value}")
        asked, answered = getattr(query, kind.asked.value), getattr(reply, kind.answered)
        return "; ".join(phrase(item, answer) for item, answer in zip(asked, answered, strict=True))

    def _rating(self, segment: Segment, rating: int | None) -> str:
        name, value = self._name(segment), self._return_of(segment)
        if rating is None:
            return f"{name}: skipped (return {_number(value)}: the answerer skips what it finds too poor to judge)"
        if self.edges is None:
            return f"{name}: rating {rating} of 10 (return {_number(value)})"
        index, where = self._bin(value)
        text = f"{name}: rating {rating} of {len(self.edges) - 1}: return {_number(value)} {where}"
        if index != rating:
            text += f" (bin {index}: the teacher's noise, or bins that moved since they were read)"
        return text

    def _preferred(self, preference: Preference, first: float, second: float, what: str) -> str:
        values = f"{what} {_number(first)} vs {_number(second)}"
        if preference is Preference.FIRST:
            return f"the first is better ({values})"
        if preference is Preference.SECOND:
            return f"the second is better ({values})"
        return f"equal: neither is clearly better ({values})"

    def _comparison(self, pair: tuple[Segment, Segment], preference: Preference | None) -> str:
        first, second = pair
        names = f"{self._name(first)} vs {self._name(second)}"
        if preference is None:
            return f"{names}: skipped (both too poor to judge)"
        return f"{names}: " + self._preferred(
            preference, self._return_of(first), self._return_of(second), "true returns"
        )

    def _demonstration(self, start: object, demonstration: Segment | None) -> str:
        asked = next((s for s in self.segments if s.start is start), None)
        whose = f"{self._name(asked)}'s" if asked is not None else "the"
        if demonstration is None:
            return f"from {whose} start: skipped"
        value = discounted_return(self.played(demonstration), self.gamma)
        own = f" ({whose} own: {_number(self._return_of(asked))})" if asked is not None else ""
        return f"a demonstration of {len(demonstration)} steps from {whose} start: return {_number(value)}{own}"

    def _correction(self, segment: Segment, correction: Correction | None) -> str:
        name, value = self._name(segment), self._return_of(segment)
        if correction is None:
            return f"{name}: skipped"
        if correction.segment is None:
            return (f"{name}: none better found (no expert beat the segment's return {_number(value)} by the "
                    "answerer's equal margin)")  # fmt: skip
        corrected = discounted_return(self.played(correction.segment), self.gamma)
        if corrected > value:
            return (f"{name}: the expert's return {_number(corrected)} beats the segment's {_number(value)} "
                    f"(a corrected segment of {len(correction.segment)} steps from its start)")  # fmt: skip
        return (f"{name}: a corrected segment of {len(correction.segment)} steps, return {_number(corrected)}, "
                f"not above the segment's {_number(value)} (the teacher's mistake)")  # fmt: skip

    def _description(self, segment: Segment, description: Description | None) -> str:
        name = self._name(segment)
        if description is None:
            return f"{name}: skipped"
        true_mean = float(np.mean(self.rewards[self._index(segment)])) if len(segment) else 0.0
        return (f"{name}: its {len(description.assignments)} steps fall in {len(description.cluster_ids)} clusters; "
                f"their judged reward, averaged over the steps, is {description.reward:.3f} per step "
                f"(the segment's true mean reward per step: {true_mean:.3f})")  # fmt: skip

    def _descriptive_preference(self, pair: tuple[Segment, Segment], judged: DescriptivePreference | None) -> str:
        first, second = pair
        names = f"{self._name(first)} vs {self._name(second)}"
        if judged is None:
            return f"{names}: skipped (both regions too poor to judge)"
        what = "judged region rewards per step"
        if judged.sampled:
            what = (
                f"judged rewards per step of the sampled clusters {judged.first_cluster} and {judged.second_cluster}:"
            )
        return f"{names}: " + self._preferred(judged.preference, *judged.rewards, what)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="oracle-ask", description="Ask a running oracle one query of each type.")
    parser.add_argument("--env", required=True)
    parser.add_argument("--namespace", default="rlhf")
    parser.add_argument("--answerer", default=None, help="answerer id (default: any live one)")
    parser.add_argument("--answerers", action="append", default=[],
                        help="answerer ids (or zid:<Zenoh id>) to believe, comma-separated (default: any)")  # fmt: skip
    add_zenoh_arguments(parser.add_argument_group("network"), connect=DEFAULT_CONNECT)
    parser.add_argument("--length", type=int, default=50, help="segment length")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wait", type=float, default=10.0, help="seconds to wait for an answerer to appear")
    parser.add_argument(
        "--timeout", type=float, default=30.0, help="seconds to wait for each answer (raise it for people)"
    )
    parser.add_argument("--types", default=None, help="comma-separated feedback types to ask (default: all six)")
    parser.add_argument("--parallel", action="store_true", help="send every query at once")
    args = parser.parse_args(argv)
    asked = {FeedbackType(t.strip()) for t in args.types.split(",")} if args.types else set(FeedbackType)
    try:
        connect = endpoints_or_default(args.connect, args.zenoh_config, "connect", (DEFAULT_CONNECT,))
        config = zenoh_config(args.mode, args.listen, connect, args.zenoh_config)
        trusted = TrustedAnswerers.parse(args.answerers)
    except ValueError as error:
        print(f"oracle-ask: {error}", file=sys.stderr)
        return 2
    where = ", ".join(connect or args.listen or ["the config file's endpoints"])
    segments = random_segments(args.env, 2, args.length, args.seed)
    sim = make_simulator(args.env)
    rewards = [played_rewards(sim, s) for s in segments]
    with zenoh.open(config) as session:
        client = FeedbackClient(session, args.env, args.namespace, trusted=trusted)
        deadline = time.monotonic() + args.wait
        while True:
            live = client.answerers()
            answerer = args.answerer or next(iter(sorted(live)), None)
            if answerer in live:
                break
            if time.monotonic() > deadline:
                print(f"oracle-ask: no answerer for {args.env} on {where}", file=sys.stderr)
                return 1
            time.sleep(0.5)
        print(f"asking {answerer} about {args.env} (two random segments of up to {args.length} steps)", flush=True)
        details = live[answerer].details
        gamma = details.get("gamma")
        edges = details.get("rating_edges")
        explainer = AnswerExplainer(
            segments,
            rewards,
            float(gamma) if isinstance(gamma, int | float) else DEFAULT_GAMMA,
            [float(e) for e in edges] if isinstance(edges, list | tuple) else None,
            lambda segment: played_rewards(sim, segment),
        )
        for line in explainer.header():
            print(f"  {line}", flush=True)
        queries = [
            q for q in one_query_per_type(args.env, segments, f"ask-{uuid.uuid4().hex[:6]}") if q.feedback_type in asked
        ]
        print_lock = threading.Lock()

        def ask(query: Query) -> None:
            started = time.perf_counter()
            try:
                reply: Reply | ErrorReply | None = client.ask(query, answerer, timeout=args.timeout)
            except TimeoutError as error:
                reply, words = None, f"no answer: {error}"
            elapsed = (time.perf_counter() - started) * 1e3
            with print_lock:  # one simulator, and the lines whole
                if reply is not None:
                    words = explainer.explain(query, reply)
                print(f"  {query.feedback_type.value:<23} {elapsed:7.1f} ms  {words}", flush=True)

        if args.parallel:
            threads = [threading.Thread(target=ask, args=(q,)) for q in queries]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        else:
            for query in queries:
                ask(query)
    return 0


if __name__ == "__main__":
    sys.exit(main())
