"""Beyond one machine, measured on network namespaces: throughput with one and two oracles, and a
query's latency through the router against a direct connection.

The machines are namespaces (``tests/support/netns.py``): a hub with ``rlhf-router``, two oracles
for one environment (``--workers 1`` each, so two oracles use two cores), and an askers' machine.
The hub also forwards IP between the machines, so an asker can reach an oracle directly (one
kernel hop, no Zenoh router) for the latency comparison. In one run:

1. throughput: ``--threads`` askers send rating queries (8 segments of 50 steps) for ``--seconds``,
   through the router, to o1 only, then to o1 and o2 in turn (the client's round robin);
2. latency: one asker sends single-segment ratings back to back, through the router and directly.

Expect near 2x items/s with two oracles on two free cores; less where the router, the askers and
the oracles' own main processes share them.

Run:  python -m bench.deployment            (root: it makes and removes network namespaces)
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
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
from network.asker import FeedbackClient
from network.trust import TrustedAnswerers
from network.zenoh_config import zenoh_config
from simulation.segments import random_segments
from tests.support import netns

ROUTER_PORT, DIRECT_PORT = 7447, 7448


# --- the load, run inside the askers' namespace --------------------------------------------------


def load(args: argparse.Namespace) -> dict[str, float]:
    """Ask until ``args.seconds`` have passed; items answered per second and latency percentiles."""
    pool = [s for s in random_segments(args.env, 400, 50, seed=0) if len(s) == 50]
    ids = itertools.count()
    latencies: list[float] = []
    items = [0]
    lock = threading.Lock()
    config = zenoh_config(args.mode, None, [args.connect])
    with zenoh.open(config) as session:
        client = FeedbackClient(session, args.env, trusted=TrustedAnswerers.parse([args.answerers]))
        deadline = time.monotonic() + 120
        while {a for a in args.answerers.split(",")} - set(client.answerers()):
            assert time.monotonic() < deadline, f"not all of {args.answerers} are up"
        client.ask(p.RatingQuery("warm", args.env, segments=tuple(pool[:1])), args.answerers.split(",")[0])

        def asker() -> None:
            while time.monotonic() < stop_at:
                n = next(ids)
                segments = tuple(pool[(n * args.segments + i) % len(pool)] for i in range(args.segments))
                answerer = client.pick(p.FeedbackType.RATING, max_age_s=60)
                started = time.perf_counter()
                reply = client.ask(p.RatingQuery(f"load-{args.tag}-{n}", args.env, segments=segments), answerer)
                assert isinstance(reply, p.RatingReply), reply
                with lock:
                    latencies.append(time.perf_counter() - started)
                    items[0] += len(segments)

        started = time.monotonic()
        stop_at = started + args.seconds
        threads = [threading.Thread(target=asker) for _ in range(args.threads)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.monotonic() - started
    return {
        "queries": len(latencies),
        "items": items[0],
        "seconds": elapsed,
        "items_per_s": items[0] / elapsed,
        "p50_ms": float(np.percentile(latencies, 50) * 1e3),
        "p99_ms": float(np.percentile(latencies, 99) * 1e3),
    }


# --- the orchestration -----------------------------------------------------------------------------


def _oracle(lab: netns.Lab, name: str, env_id: str, work: Path, cache: Path) -> None:
    state = work / name / "state"
    seed_calibration(cache, state, env_id)
    argv = [sys.executable, "-m", "oracle_server.cli", "--env", env_id, "--answerer-id", name,
            "--state-dir", str(state), "--expert-dir", str(SHIPPED_EXPERT_DIR), "--workers", "1",
            "--rating-window", "0", "--log-level", "WARNING", "--mode", "peer",
            "--connect", f"tcp/{lab.hub_address(name)}:{ROUTER_PORT}",
            "--listen", f"tcp/{lab.address(name)}:{DIRECT_PORT}"]  # fmt: skip
    lab.spawn(name, argv, work / f"{name}.log")


def _load(lab: netns.Lab, env_id: str, tag: str, connect: str, mode: str, answerers: str, threads: int,
          segments: int, seconds: float) -> dict[str, float]:  # fmt: skip
    argv = [sys.executable, "-m", "bench.deployment", "load", "--env", env_id, "--tag", tag, "--connect", connect,
            "--mode", mode, "--answerers", answerers, "--threads", str(threads), "--segments", str(segments),
            "--seconds", str(seconds)]  # fmt: skip
    done = lab.run("askers", argv, timeout=seconds + 300)
    if done.returncode != 0:
        raise RuntimeError(f"the load {tag} failed:\n{done.stdout}\n{done.stderr}")
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"{tag}: {result}", flush=True)
    return result


def run(args: argparse.Namespace) -> dict[str, object]:
    work = Path(tempfile.mkdtemp(prefix="deployment-"))
    with netns.Lab(["o1", "o2", "askers"]) as lab:
        for name in ("o1", "o2", "askers"):  # the hub routes IP between them, for the direct path
            subprocess.run(lab.command(name, ["ip", "route", "add", "default", "via", lab.hub_address(name)]),
                           check=True)  # fmt: skip
        subprocess.run(lab.command("hub", ["sysctl", "-qw", "net.ipv4.ip_forward=1"]), check=True)
        lab.spawn("hub", [sys.executable, "-m", "network.router", "--listen", f"tcp/0.0.0.0:{ROUTER_PORT}",
                          "--log-level", "WARNING"], work / "router.log")  # fmt: skip
        time.sleep(2.0)
        for name in ("o1", "o2"):
            _oracle(lab, name, args.env, work, args.cache_dir)
        routed = f"tcp/{lab.hub_address('askers')}:{ROUTER_PORT}"
        common = dict(threads=args.threads, segments=8, seconds=args.seconds)
        one = _load(lab, args.env, "one", routed, "client", "o1", **common)  # type: ignore[arg-type]
        keep_calibration(args.cache_dir, work / "o1" / "state", args.env)
        two = _load(lab, args.env, "two", routed, "client", "o1,o2", **common)  # type: ignore[arg-type]
        single = dict(threads=1, segments=1, seconds=args.seconds / 2)
        via_router = _load(lab, args.env, "via-router", routed, "client", "o1", **single)  # type: ignore[arg-type]
        direct = _load(lab, args.env, "direct", f"tcp/{lab.address('o1')}:{DIRECT_PORT}", "peer", "o1",
                       **single)  # type: ignore[arg-type]  # fmt: skip
    return {
        "env": args.env,
        "threads": args.threads,
        "seconds": args.seconds,
        "one_oracle": one,
        "two_oracles": two,
        "throughput_ratio": two["items_per_s"] / one["items_per_s"],
        "via_router": via_router,
        "direct": direct,
        "command": "python -m bench.deployment " + " ".join(sys.argv[1:]),
    }


def report(result: dict[str, object]) -> str:
    one, two = result["one_oracle"], result["two_oracles"]
    routed, direct = result["via_router"], result["direct"]
    assert isinstance(one, dict) and isinstance(two, dict) and isinstance(routed, dict) and isinstance(direct, dict)
    rows = [f"| {n} | {r['queries']} | {r['items']} | {r['items_per_s']:.1f} | {r['p50_ms']:.0f} | {r['p99_ms']:.0f} |"
            for n, r in (("1", one), ("2", two))]  # fmt: skip
    return "\n".join([
        f"# Beyond one machine: {result['env']} on network namespaces",
        "",
        f"`{result['command']}`: a router on a hub namespace, oracles with one worker each on their own",
        f"namespaces, {result['threads']} askers on a fourth, {result['seconds']:.0f} s per throughput phase,",
        "on this machine's two cores (the router, the askers and the oracles' main processes share them).",
        "",
        "| oracles | queries | items | items/s | p50 ms | p99 ms |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
        f"Two oracles: **{result['throughput_ratio']:.2f}x** the items/s of one.",
        "",
        "| one asker, 1-segment ratings back to back | queries | p50 ms | p99 ms |",
        "|---|---|---|---|",
        f"| through the router | {routed['queries']} | {routed['p50_ms']:.1f} | {routed['p99_ms']:.1f} |",
        f"| direct (peer to the oracle) | {direct['queries']} | {direct['p50_ms']:.1f} | {direct['p99_ms']:.1f} |",
        "",
    ])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command")
    loading = sub.add_parser("load", help="(inside the askers' namespace) the load of one phase")
    for flag, default in (("--env", "Hopper-v5"), ("--tag", "load"), ("--connect", ""), ("--mode", "client"),
                          ("--answerers", "o1")):  # fmt: skip
        loading.add_argument(flag, default=default)
    loading.add_argument("--threads", type=int, default=8)
    loading.add_argument("--segments", type=int, default=8)
    loading.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--threads", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/calibration_cache"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/deployment.json"))
    args = parser.parse_args()
    if args.command == "load":
        print(json.dumps(load(args)), flush=True)
        return 0
    if (reason := netns.unavailable()) is not None:
        print(f"bench.deployment: {reason}", file=sys.stderr)
        return 2
    result = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(report(result))
    print(report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
