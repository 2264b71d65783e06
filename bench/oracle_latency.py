"""Latency and throughput of the oracle over Zenoh, against the same call in-process and a bare echo.

For each feedback type, in one run and interleaved query by query (the machine is shared and
noisy: only ratios within a run mean much):

- zenoh: a query to ``oracle-server`` in another process, from encoding the query to decoding the
  reply on the asking side;
- in-process: ``Oracle.answer`` of the same query, timed inside a third process that holds an
  oracle of its own (same workers, same state; not in the asking process, whose interpreter its
  background threads would otherwise share);
- echo: a bare Zenoh get to an echo process, sending the same query bytes and getting back as
  many bytes as the oracle's reply.

Target: ``(zenoh - in-process) / echo <= 1.5`` at the median. Then throughput of rating queries
with 1 and with 4 concurrent client processes (target: 4 clients >= 1.5x one client).

Run:  python bench/oracle_latency.py --env Walker2d-v5   (the shipped experts)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import zenoh

from experts.loading import SHIPPED_EXPERT_DIR, ExpertFiles
from experts.training import train_expert
from ground_truth.config import WorldConfig
from network.asker import FeedbackClient
from network.processes import oracle_command
from network.zenoh_config import MSGPACK, free_port, zenoh_config
from oracle_server.ask import one_query_per_type
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from protocol import ErrorReply, FeedbackType, Query, RatingQuery, decode, encode
from simulation.segments import random_segments

ECHO_KEY = "bench/echo"


# --- helper processes --------------------------------------------------------------------------


def serve_echo(port: int) -> None:
    """Reply to every get on ECHO_KEY with as many bytes as its attachment asks for."""
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))

    def on_query(query: zenoh.Query) -> None:
        with query:
            size = int(query.attachment.to_bytes()) if query.attachment is not None else 0
            query.reply(query.key_expr, bytes(size), encoding=MSGPACK)

    with zenoh.open(zenoh_config("peer", listen=[f"tcp/127.0.0.1:{port}"])) as session:
        queryable = session.declare_queryable(ECHO_KEY, on_query, complete=True)
        print("ready", flush=True)
        while not stop[0]:
            time.sleep(0.1)
        queryable.undeclare()


def client_loop(env_id: str, port: int, answerer: str, seconds: float, seed: int) -> None:
    """Ask rating queries back to back for ``seconds``; print how many were answered."""
    segment = random_segments(env_id, 1, 50, seed)[0]
    with zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"])) as session:
        client = FeedbackClient(session, env_id)
        while answerer not in client.answerers():
            time.sleep(0.1)
        print("ready", flush=True)
        start_at = float(sys.stdin.readline())  # all clients start together
        time.sleep(max(0.0, start_at - time.time()))
        count, deadline = 0, time.time() + seconds
        while time.time() < deadline:
            reply = client.ask(RatingQuery(f"tp-{seed}-{count}", env_id, (segment,)), answerer)
            assert type(reply).__name__ == "RatingReply", reply
            count += 1
        print(json.dumps({"answered": count, "seconds": seconds}), flush=True)


def run_in_process(env_id: str, expert_dir: Path, state_dir: Path, workers: int) -> None:
    """Answer queries read from stdin with ``Oracle.answer``; write the seconds each call took.

    The in-process oracle lives in its own process, so its workers and background threads do not
    share an interpreter with the asking client (which a learner would not either).
    Framing: a 4-byte little-endian length, then the encoded query; the reply is one text line.
    """
    world = WorldConfig(env_id=env_id, expert_dir=expert_dir, state_dir=state_dir, n_workers=workers)
    oracle = Oracle.create(OracleConfig(world), "oracle-local")
    try:
        print("ready", flush=True)
        while header := sys.stdin.buffer.read(4):
            query = decode(sys.stdin.buffer.read(int.from_bytes(header, "little")))
            started = time.perf_counter()
            oracle.answer(query)  # type: ignore[arg-type]
            print(time.perf_counter() - started, flush=True)
    finally:
        oracle.close()


class InProcessRunner:
    """Talks to a ``run_in_process`` subprocess."""

    def __init__(self, env_id: str, expert_dir: Path, state_dir: Path, workers: int) -> None:
        self.proc = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--in-process-runner",
                "--env",
                env_id,
                "--expert-dir",
                str(expert_dir),
                "--state-dir",
                str(state_dir),
                "--workers",
                str(workers),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == b"ready"

    def answer_seconds(self, payload: bytes) -> float:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(len(payload).to_bytes(4, "little") + payload)
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


# --- measurement -------------------------------------------------------------------------------


@dataclass
class Series:
    zenoh: list[float]
    in_process: list[float]
    echo: list[float]
    service_overhead: list[float]
    """Per query: the round trip minus the server's own time for ``Oracle.answer`` (its attachment)."""
    query_bytes: int
    reply_bytes: int
    parts: dict[str, list[float]]
    """Per query, where the round trip went: the asker's encode and decode, the server's
    ``queued_s``, ``decode_s``, ``answer_s`` and ``encode_s`` (its attachment), and ``transport``,
    the rest (Zenoh both ways, to compare with the echo)."""


SERVER_PARTS = ("queued_s", "decode_s", "answer_s", "encode_s")
"""The server's own timings, from its reply's attachment."""
PARTS = ("client_encode", *SERVER_PARTS, "transport", "client_decode")


def _percentiles(values: list[float]) -> dict[str, float]:
    array = np.array(values) * 1e6
    return {"p50_us": float(np.percentile(array, 50)), "p99_us": float(np.percentile(array, 99))}


def _timings(attachment: zenoh.ZBytes | None) -> dict[str, float]:
    """The server's ``name=seconds;...`` attachment (docs/protocol.md § 1)."""
    if attachment is None:
        return {}
    pairs = (item.split("=", 1) for item in attachment.to_bytes().decode().split(";") if "=" in item)
    return {name: float(value) for name, value in pairs}


def measure(
    env_id: str,
    runner: InProcessRunner,
    client: FeedbackClient,
    session: zenoh.Session,
    answerer: str,
    n: int,
    segments: list,
) -> dict[FeedbackType, Series]:
    results: dict[FeedbackType, Series] = {}
    for feedback_type in FeedbackType:
        series = Series([], [], [], [], 0, 0, {part: [] for part in PARTS})
        query_key = client.keys.query(env_id, feedback_type, answerer)
        for rep in range(n + 5):  # 5 warm-up rounds
            query: Query = one_query_per_type(env_id, segments, f"b{rep}")[list(FeedbackType).index(feedback_type)]
            started = time.perf_counter()
            payload = encode(query)
            sent = time.perf_counter()
            replies = list(session.get(query_key, payload=payload, encoding=MSGPACK, timeout=60))
            sample = replies[0].ok if replies else None
            if sample is None:
                raise RuntimeError(f"{feedback_type.value}: no reply")
            received = time.perf_counter()
            reply = decode(sample.payload.to_bytes())
            decoded = time.perf_counter()
            zenoh_s = decoded - started
            server = _timings(sample.attachment)
            if isinstance(reply, ErrorReply):
                raise RuntimeError(f"{feedback_type.value}: {reply.code.value}: {reply.message}")
            reply_size = len(encode(reply))
            in_process_s = runner.answer_seconds(encode(replace(query, query_id=f"i{rep}")))  # type: ignore[type-var]
            echo_started = time.perf_counter()
            echoed = list(session.get(ECHO_KEY, payload=payload, attachment=str(reply_size).encode(), timeout=10))
            echo_s = time.perf_counter() - echo_started
            assert echoed and echoed[0].ok is not None and len(echoed[0].ok.payload.to_bytes()) == reply_size
            if rep >= 5:
                series.zenoh.append(zenoh_s)
                series.service_overhead.append(zenoh_s - server["answer_s"])
                series.in_process.append(in_process_s)
                series.echo.append(echo_s)
                series.query_bytes, series.reply_bytes = len(payload), reply_size
                on_server = {name: server[name] for name in SERVER_PARTS}
                parts = {
                    **on_server,
                    "client_encode": sent - started,
                    "client_decode": decoded - received,
                    "transport": (received - sent) - sum(on_server.values()),
                }
                for name, seconds in parts.items():
                    series.parts[name].append(seconds)
        results[feedback_type] = series
    return results


def throughput(env_id: str, port: int, answerer: str, n_clients: int, seconds: float) -> float:
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--client-loop",
                "--env",
                env_id,
                "--port",
                str(port),
                "--answerer",
                answerer,
                "--seconds",
                str(seconds),
                "--seed",
                str(i),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(n_clients)
    ]
    for proc in procs:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    start_at = time.time() + 0.5
    for proc in procs:
        assert proc.stdin is not None
        proc.stdin.write(f"{start_at}\n")
        proc.stdin.flush()
    total = 0
    for proc in procs:
        out, _ = proc.communicate(timeout=seconds + 60)
        total += json.loads(out.strip().splitlines()[-1])["answered"]
    return total / seconds


def start(command: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(command, stdout=subprocess.PIPE, text=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument("--expert-dir", type=Path, default=SHIPPED_EXPERT_DIR)
    parser.add_argument("--queries", type=int, default=200, help="measured queries per type")
    parser.add_argument("--seconds", type=float, default=10.0, help="duration of each throughput run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("bench/results/oracle_latency.json"))
    parser.add_argument("--serve-echo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--client-loop", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--in-process-runner", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--state-dir", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--answerer", default="oracle-bench", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_echo:
        serve_echo(args.port)
        return 0
    if args.in_process_runner:
        run_in_process(args.env, args.expert_dir, args.state_dir, args.workers)
        return 0
    if args.client_loop:
        client_loop(args.env, args.port, args.answerer, args.seconds, args.seed)
        return 0

    work = Path(tempfile.mkdtemp(prefix="oracle-bench-"))
    expert_dir = args.expert_dir
    if not ExpertFiles.find(expert_dir, args.env).experts:
        print(
            f"no experts in {expert_dir}: training two tiny ones (numbers for demonstrations and corrections "
            "then reflect short expert rollouts)"
        )
        expert_dir = work / "experts"
        for seed in (0, 1):
            train_expert(args.env, expert_dir, timesteps=4096, seed=seed, n_checkpoints=2)
    oracle_port, echo_port = free_port(), free_port()
    server = start(
        oracle_command(
            args.env,
            port=oracle_port,
            answerer_id=args.answerer,
            expert_dir=expert_dir,
            state_dir=work / "server_state",
            extra=["--workers", str(args.workers), "--max-pending", "256", "--log-level", "WARNING"],
        )
    )
    echo = start([sys.executable, __file__, "--serve-echo", "--port", str(echo_port)])
    runner = None
    try:
        config = zenoh_config("peer", connect=[f"tcp/127.0.0.1:{oracle_port}", f"tcp/127.0.0.1:{echo_port}"])
        with zenoh.open(config) as session:
            client = FeedbackClient(session, args.env)
            deadline = time.time() + 600
            while args.answerer not in client.answerers():
                if server.poll() is not None or time.time() > deadline:
                    raise RuntimeError("oracle-server did not start")
                time.sleep(0.5)
            assert echo.stdout is not None and echo.stdout.readline().strip() == "ready"
            # The in-process oracle starts from a copy of the server's state, so both answer alike.
            shutil.copytree(work / "server_state", work / "local_state")
            runner = InProcessRunner(args.env, expert_dir, work / "local_state", args.workers)
            segments = random_segments(args.env, 2, 50, seed=0)
            print(
                f"{args.env}: segments of {[len(s) for s in segments]} steps (random behaviour), "
                f"{len(ExpertFiles.find(expert_dir, args.env).experts)} experts, {args.workers} workers, "
                f"{args.queries} queries per type"
            )
            results = measure(args.env, runner, client, session, args.answerer, args.queries, segments)
            status = client.status(args.answerer)
            server_side: dict[str, dict[str, float]] = status.details["latency"] if status else {}  # type: ignore[assignment]
        runner.close()
        runner = None
        one = throughput(args.env, oracle_port, args.answerer, 1, args.seconds)
        four = throughput(args.env, oracle_port, args.answerer, 4, args.seconds)
    finally:
        if runner is not None:
            runner.close()
        for proc in (server, echo):
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        shutil.rmtree(work, ignore_errors=True)

    report: dict[str, object] = {
        "env": args.env,
        "workers": args.workers,
        "queries": args.queries,
        "cpu_count": os.cpu_count(),
        "types": {},
    }
    print(
        f"\n{'type':<23} {'bytes q/r':>13} {'zenoh p50/p99 us':>18} {'in-proc p50/p99':>17} "
        f"{'echo p50/p99':>15} {'(z-i)/echo':>10} {'server p50':>10} {'added p50':>9} {'added/echo':>10}"
    )
    for feedback_type, s in results.items():
        z, i, e = _percentiles(s.zenoh), _percentiles(s.in_process), _percentiles(s.echo)
        ratio = (z["p50_us"] - i["p50_us"]) / e["p50_us"]
        # Per query, what the service adds to the very call it makes (round trip minus the server's
        # own Oracle.answer time): free of the compute's run-to-run noise, which the three-way
        # ratio above is not.
        overhead = _percentiles(s.service_overhead)
        per_query_ratio = overhead["p50_us"] / e["p50_us"]
        # The server's own p50 (decode + answer + encode, from its status).
        server_us = float(server_side.get(feedback_type.value, {}).get("p50_ms", float("nan"))) * 1e3
        parts = {name: float(np.median(values) * 1e6) for name, values in s.parts.items()}
        report["types"][feedback_type.value] = {  # type: ignore[index]
            "parts_p50_us": parts,
            "server_side_p50_us": server_us,
            "service_overhead": overhead,
            "service_overhead_ratio_p50": per_query_ratio,
            "zenoh": z,
            "in_process": i,
            "echo": e,
            "overhead_ratio_p50": ratio,
            "query_bytes": s.query_bytes,
            "reply_bytes": s.reply_bytes,
        }
        print(
            f"{feedback_type.value:<23} {s.query_bytes:>6}/{s.reply_bytes:<6} {z['p50_us']:>8.0f}/{z['p99_us']:<9.0f}"
            f" {i['p50_us']:>7.0f}/{i['p99_us']:<9.0f} {e['p50_us']:>6.0f}/{e['p99_us']:<8.0f} {ratio:>10.2f}"
            f" {server_us:>10.0f} {overhead['p50_us']:>9.0f} {per_query_ratio:>10.2f}"
        )
    print("\nwhere the round trip went, p50 us (transport: the rest, Zenoh both ways; compare with echo):")
    print(f"{'type':<23} " + " ".join(f"{name:>13}" for name in PARTS) + f" {'echo':>7}")
    for feedback_type, s in results.items():
        parts = report["types"][feedback_type.value]["parts_p50_us"]  # type: ignore[index]
        echo_us = float(np.median(s.echo) * 1e6)
        print(f"{feedback_type.value:<23} " + " ".join(f"{parts[name]:>13.0f}" for name in PARTS) + f" {echo_us:>7.0f}")
    report["throughput"] = {"one_client_qps": one, "four_clients_qps": four, "speedup": four / one}
    print(f"\nrating throughput: 1 client {one:.0f} q/s, 4 clients {four:.0f} q/s, speed-up {four / one:.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
