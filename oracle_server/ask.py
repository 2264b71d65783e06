"""``oracle-ask``: ask a running answerer for feedback by hand, one query of each type.

It plays a few random steps in its own copy of the environment, cuts segments with their
start-state snapshots, sends one query per type (or of ``--types``; all at once with
``--parallel``, as people answer them in any order) and prints the answers in words.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
import uuid
from collections.abc import Sequence

import zenoh

from network.asker import FeedbackClient
from network.server_cli import add_zenoh_arguments
from network.trust import TrustedAnswerers
from network.zenoh_config import endpoints_or_default, zenoh_config
from protocol import (
    ComparisonQuery,
    CorrectionQuery,
    CorrectionReply,
    DemonstrationQuery,
    DescriptionQuery,
    DescriptivePreferenceQuery,
    ErrorReply,
    FeedbackType,
    Query,
    RatingQuery,
    Reply,
    Segment,
)
from simulation.segments import random_segments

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


def describe(reply: Reply | ErrorReply) -> str:
    """The answer in words."""
    if isinstance(reply, ErrorReply):
        return f"error {reply.code.value}: {reply.message}"
    if isinstance(reply, CorrectionReply):
        c = reply.corrections[0]
        if c is None:
            return "skipped"
        return "no better behaviour found" if c.segment is None else f"a corrected segment of {len(c.segment)} steps"
    fields = ("ratings", "preferences", "demonstrations", "descriptions")
    items = next(getattr(reply, f) for f in fields if hasattr(reply, f))
    words = []
    for item in items:
        if item is None:
            words.append("skipped")
        elif isinstance(item, Segment):
            words.append(f"a demonstration of {len(item)} steps")
        elif hasattr(item, "clusters"):
            words.append(f"{len(item.clusters)} clusters, region reward {item.reward:.3f}")
        elif hasattr(item, "first"):
            words.append(
                f"{item.preference.value} (region rewards {item.first.reward:.3f} vs {item.second.reward:.3f})"
            )
        else:
            words.append(str(getattr(item, "value", item)))
    return ", ".join(words)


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
        queries = [
            q for q in one_query_per_type(args.env, segments, f"ask-{uuid.uuid4().hex[:6]}") if q.feedback_type in asked
        ]
        print_lock = threading.Lock()

        def ask(query: Query) -> None:
            started = time.perf_counter()
            try:
                words = describe(client.ask(query, answerer, timeout=args.timeout))
            except TimeoutError as error:
                words = f"no answer: {error}"
            elapsed = (time.perf_counter() - started) * 1e3
            with print_lock:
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
