"""Fairness: a small asker's latency beside a large asker's work, against the small asker alone.

Issue 14's stall: a demonstration query with ~100 starts of 1,000 steps held both workers for
~50 s, and another client's 9 ms rating waited behind all of it. Now simulation is shared out per
asker in tasks of about one item, so the small asker should wait for at most about one item's work
per query. In one run, on one oracle:

1. solo: the small asker sends ``--queries`` rating queries (8 segments of 50 steps) back to back;
2. loaded: the same, while two large-asker threads send demonstration queries (24 starts x 1,000
   steps from every expert: ~96,000 simulated steps each, just under the cost cap) back to back.

Target: loaded p99 <= 2 x solo p99 + one item (one expert's 1,000-step rollout from one start,
measured here as the large query's solo latency x workers / (starts x experts); at beta 0 no random rollouts run).

Run:  python -m bench.oracle_fairness --env Walker2d-v5
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

import protocol as p
from bench.calibration_cache import keep_calibration, seed_calibration
from experts import SHIPPED_EXPERT_DIR
from network import processes
from network.zenoh_config import MSGPACK, free_port, zenoh_config
from simulation.segments import random_segments

ANSWERER = "fairness-oracle"
LARGE_STARTS, LARGE_HORIZON = 24, 1000


PARTS: dict[str, list[float]] = {}
"""The server's own timings of the small asker's replies (their attachment), by tag and part."""


def ask(session: zenoh.Session, env_id: str, asker: str, query: p.Query, tag: str | None = None) -> float:
    """Seconds until the reply, which must be the query's reply type (its server timings kept under
    ``tag``)."""
    key = f"{p.Keys().query(env_id, query.feedback_type, ANSWERER)}?asker={asker}"
    started = time.perf_counter()
    replies = list(session.get(key, payload=p.encode(query), encoding=MSGPACK, timeout=300))
    seconds = time.perf_counter() - started
    assert replies and replies[0].ok is not None, f"no reply to {query.query_id}"
    reply = p.decode(replies[0].ok.payload.to_bytes())
    assert isinstance(reply, p.KINDS[query.feedback_type].reply), reply
    attachment = replies[0].ok.attachment
    if tag is not None and attachment is not None:
        for part in attachment.to_bytes().decode().split(";"):
            name, value = part.split("=")
            PARTS.setdefault(f"{tag}/{name}", []).append(float(value))
    return seconds


def parts_p50_ms() -> dict[str, float]:
    """Median of each server timing of the measured small queries, in ms."""
    return {k: float(np.median(v) * 1e3) for k, v in sorted(PARTS.items()) if not k.startswith("warm")}


def small_latencies(session: zenoh.Session, env_id: str, pool: list[p.Segment], n: int, tag: str) -> list[float]:
    return [
        ask(
            session,
            env_id,
            "small",
            p.RatingQuery(f"small-{tag}-{i}", env_id, segments=tuple(pool[8 * i % 392 :][:8])),
            tag,
        )
        for i in range(n)
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/calibration_cache"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/oracle_fairness.json"))
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="oracle-fairness-"))
    seed_calibration(args.cache_dir, work / "state", args.env)
    port = free_port()
    command = processes.oracle_command(
        args.env, port=port, answerer_id=ANSWERER, expert_dir=SHIPPED_EXPERT_DIR, state_dir=work / "state",
        extra=["--workers", str(args.workers), "--log-level", "WARNING", "--rating-window", "0"],
    )  # fmt: skip
    server = processes.spawn(command, log_path=work / "oracle.log", cwd=work)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        status = processes.wait_until_answering(endpoint, args.env, answerer_id=ANSWERER, process=server, timeout_s=900)
        keep_calibration(args.cache_dir, work / "state", args.env)
        experts = len(status.details["experts"])  # type: ignore[arg-type]
        pool = random_segments(args.env, 400, 50, seed=0)
        starts = tuple(s.start for s in random_segments(args.env, LARGE_STARTS, 1, seed=1))
        with zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:
            small_latencies(session, args.env, pool, 10, "warm")
            solo = small_latencies(session, args.env, pool, args.queries, "solo")
            large_solo = ask(
                session,
                args.env,
                "large",
                p.DemonstrationQuery("large-solo", args.env, starts=starts, horizon=LARGE_HORIZON),
            )
            item_s = large_solo * args.workers / (LARGE_STARTS * experts)
            stop, large_done = threading.Event(), []

            def large_asker(index: int) -> None:
                with zenoh.open(zenoh_config("peer", connect=[endpoint])) as own:
                    n = 0
                    while not stop.is_set():
                        n += 1
                        query = p.DemonstrationQuery(
                            f"large-{index}-{n}", args.env, starts=starts, horizon=LARGE_HORIZON
                        )
                        large_done.append(ask(own, args.env, "large", query))

            threads = [threading.Thread(target=large_asker, args=(i,)) for i in range(2)]
            for thread in threads:
                thread.start()
            time.sleep(2.0)  # the large asker's work fills the queue
            loaded = small_latencies(session, args.env, pool, args.queries, "loaded")
            stop.set()
            for thread in threads:
                thread.join(timeout=600)
    finally:
        processes.stop(server)
    p99_solo, p99_loaded = float(np.percentile(solo, 99)), float(np.percentile(loaded, 99))
    bound = 2 * p99_solo + item_s
    result = {
        "command": " ".join(["python -m bench.oracle_fairness", *sys.argv[1:]]),
        "env": args.env, "workers": args.workers, "experts": experts,
        "small_query": "rating, 8 segments x 50 steps",
        "large_query": f"demonstration, {LARGE_STARTS} starts x {LARGE_HORIZON} steps",
        "small_solo_ms": {"p50": float(np.median(solo) * 1e3), "p99": p99_solo * 1e3},
        "small_loaded_ms": {"p50": float(np.median(loaded) * 1e3), "p99": p99_loaded * 1e3},
        "large_solo_s": large_solo, "large_answered_while_loaded": len(large_done),
        "one_item_ms": item_s * 1e3, "bound_ms": bound * 1e3, "met": p99_loaded <= bound,
        "small_server_parts_p50_ms": parts_p50_ms(),
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0 if result["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
