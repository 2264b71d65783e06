"""Soak: one oracle, 8 concurrent askers, a simulation worker killed every minute, 1 % hostile queries.

Each asker (its own Zenoh session, its own ``asker`` name) sends ordinary queries of all six types
(8-32 items of random behaviour) back to back; one query in a hundred is hostile but valid-looking:
a last action of 1e6, a start state with a 4e6 N push, a start moving at 1e4 m/s (it replays: it
must be answered and kept out of the shared state), a demonstration over the cost cap, a correction
whose first segment does not replay. Every ``--kill-every-s`` the driver ``kill -9``s one worker.

Reported: answered / overloaded (retried) / failed / lost / wrong, p50 and p99 latency per type,
worker restarts, and the rating edges and reference ratings before and after. "Wrong": a valid
query answered with another reply type or item count, a hostile query not answered with its own
error code, or a reference segment's rating moved by more than one bin.

Run:  python -m bench.oracle_soak --env Walker2d-v5 --duration-s 600
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

import protocol as p
from bench.calibration_cache import keep_calibration, seed_calibration
from experts import SHIPPED_EXPERT_DIR
from experts.loading import ExpertFiles, load_expert
from network import processes
from network.zenoh_config import MSGPACK, free_port, zenoh_config
from protocol.kinds import KINDS, Asked, answered_items, asked_items
from simulation.segments import random_segments
from simulation.simulators import MujocoSimulator, make_simulator

ANSWERER = "soak-oracle"
TIMEOUT_S = 60.0
HOSTILE_SHARE = 0.01
TYPE_WEIGHTS = {
    p.FeedbackType.RATING: 0.30,
    p.FeedbackType.COMPARISON: 0.30,
    p.FeedbackType.DESCRIPTION: 0.15,
    p.FeedbackType.DESCRIPTIVE_PREFERENCE: 0.10,
    p.FeedbackType.DEMONSTRATION: 0.08,
    p.FeedbackType.CORRECTION: 0.07,
}


@dataclass
class Tally:
    """What the askers saw (thread-safe through ``lock``)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    counts: Counter[str] = field(default_factory=Counter)
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    wrong: list[str] = field(default_factory=list)

    def add(self, outcome: str, feedback_type: str | None = None, latency: float | None = None) -> None:
        with self.lock:
            self.counts[outcome] += 1
            if feedback_type is not None and latency is not None:
                self.latencies[feedback_type].append(latency)

    def mistake(self, what: str) -> None:
        with self.lock:
            self.counts["wrong"] += 1
            self.wrong.append(what)


def _edited(sim: MujocoSimulator, edit: object, seed: int) -> p.Segment:
    """A one-step segment from an edited start, recorded as the asker's simulator records it."""
    sim.action_space.seed(seed)
    sim.reset(seed=seed)
    for _ in range(5):
        sim.step(sim.action_space.sample())
    edit(sim.env.unwrapped.data)  # type: ignore[attr-defined,operator]
    start = sim.snapshot()
    observation = np.asarray(sim.env.unwrapped._get_obs(), dtype=np.float64)  # type: ignore[attr-defined]
    action = np.zeros(sim.action_space.shape or (), dtype=np.float32)
    sim.step(action)
    return p.Segment(observations=observation[None], actions=action[None], start=start)


def hostile_queries(env_id: str, pool: list[p.Segment]) -> list[tuple[p.Query, p.ErrorCode | None]]:
    """Valid-looking queries and the error code each must get (None: answered, kept out of the state)."""
    sim = make_simulator(env_id)
    assert isinstance(sim, MujocoSimulator)
    base = pool[0]
    actions = np.array(base.actions)
    actions[-1, 0] = 1e6
    pushed = _edited(sim, lambda data: data.xfrc_applied.flat.__setitem__(6, 4e6), seed=1)
    fast = _edited(sim, lambda data: data.qvel.__setitem__(0, 1e4), seed=2)
    garbage = p.Segment(base.observations + 1.0, base.actions, base.start)
    return [
        (
            p.RatingQuery("h", env_id, segments=(p.Segment(base.observations, actions, base.start),)),
            p.ErrorCode.ACTION_OUT_OF_RANGE,
        ),
        (p.RatingQuery("h", env_id, segments=(pushed,)), p.ErrorCode.IMPLAUSIBLE_STATE),
        (p.RatingQuery("h", env_id, segments=(fast,)), None),
        (
            p.DemonstrationQuery("h", env_id, starts=tuple(s.start for s in pool[:100]), horizon=1000),
            p.ErrorCode.QUERY_TOO_COSTLY,
        ),
        (p.CorrectionQuery("h", env_id, segments=(garbage, *pool[1:16])), p.ErrorCode.SEGMENT_DOES_NOT_REPLAY),
    ]


def ordinary_query(rng: random.Random, env_id: str, pool: list[p.Segment], query_id: str) -> p.Query:
    feedback_type = rng.choices(list(TYPE_WEIGHTS), weights=list(TYPE_WEIGHTS.values()))[0]
    n = rng.randint(8, 32)
    segments = rng.sample(pool, 2 * n if KINDS[feedback_type].pair else n)
    kind = KINDS[feedback_type]
    if kind.asked is Asked.START:
        return p.DemonstrationQuery(query_id, env_id, starts=tuple(s.start for s in segments), horizon=50)
    items: Any = tuple(zip(segments[::2], segments[1::2], strict=True)) if kind.pair else tuple(segments)
    return kind.query(query_id=query_id, env_id=env_id, **{kind.asked.value: items})


def ask(session: zenoh.Session, env_id: str, asker: str, query: p.Query) -> tuple[p.Reply | p.ErrorReply | None, float]:
    key = f"{p.Keys().query(env_id, query.feedback_type, ANSWERER)}?asker={asker}"
    started = time.perf_counter()
    replies = list(session.get(key, payload=p.encode(query), encoding=MSGPACK, timeout=TIMEOUT_S))
    latency = time.perf_counter() - started
    if not replies or replies[0].ok is None:
        return None, latency
    message = p.decode(replies[0].ok.payload.to_bytes())
    return message, latency  # type: ignore[return-value]


def asker_loop(
    index: int,
    endpoint: str,
    env_id: str,
    pool: list[p.Segment],
    hostile: list[tuple[p.Query, p.ErrorCode | None]],
    stop: threading.Event,
    tally: Tally,
) -> None:
    rng = random.Random(index)
    name = f"asker{index}"
    with zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:
        n = 0
        while not stop.is_set():
            n += 1
            query_id = f"{name}-{n}"
            if rng.random() < HOSTILE_SHARE:
                template, expected = rng.choice(hostile)
                query = type(template)(**{**template.__dict__, "query_id": query_id})  # type: ignore[arg-type]
            else:
                query, expected = ordinary_query(rng, env_id, pool, query_id), None
                template = None
            for attempt in range(50):
                reply, latency = ask(session, env_id, name, query)
                if isinstance(reply, p.ErrorReply) and reply.code is p.ErrorCode.OVERLOADED:
                    tally.add("overloaded")
                    time.sleep(min(0.05 * 2**attempt, 2.0))
                    continue
                break
            _judge(query, template, expected, reply, latency, tally)


def _judge(
    query: p.Query, template: p.Query | None, expected: p.ErrorCode | None, reply: object, latency: float, tally: Tally
) -> None:
    if reply is None:
        tally.add("lost")
        return
    if template is not None:  # hostile
        code = reply.code if isinstance(reply, p.ErrorReply) else None
        if code is not expected:
            tally.mistake(f"hostile {type(query).__name__} expected {expected} got {code or type(reply).__name__}")
        tally.add("hostile_refused" if expected else "hostile_answered")
        return
    if isinstance(reply, p.ErrorReply):
        tally.add(f"failed_{reply.code.value}")
        return
    if not isinstance(reply, KINDS[query.feedback_type].reply) or len(answered_items(reply)) != len(asked_items(query)):
        tally.mistake(f"{query.query_id}: {type(reply).__name__} for {type(query).__name__}")
        return
    tally.add("answered", query.feedback_type.value, latency)


def worker_pids(server_pid: int) -> list[int]:
    """The oracle's simulation workers (its children running multiprocessing's spawn_main)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        parent = int(stat[stat.rindex(")") + 2 :].split()[1])
        if parent == server_pid and b"spawn_main" in cmdline:
            pids.append(int(entry))
    return pids


def policy_segments(env_id: str, n: int, length: int, seed: int) -> list[p.Segment]:
    """``n`` segments of the shipped policies' own behaviour (experts and checkpoints, as the
    calibration set has), cut at random points of their episodes, recorded in a local simulator."""
    files = ExpertFiles.find(SHIPPED_EXPERT_DIR, env_id)
    policies = [load_expert(path) for path in (*files.experts, *files.checkpoints)]
    sim, rng = make_simulator(env_id), np.random.default_rng(seed)
    found: list[p.Segment] = []
    while len(found) < n:
        policy = policies[len(found) % len(policies)]
        obs = sim.reset(seed=int(rng.integers(2**31)))
        for _ in range(int(rng.integers(0, 400))):  # somewhere into the episode
            obs, _, terminated, truncated = sim.step(policy.act(obs[None])[0])
            if terminated or truncated:
                obs = sim.reset(seed=int(rng.integers(2**31)))
        start, observations, actions = sim.snapshot(), [], []
        for _ in range(length):
            action = policy.act(obs[None])[0]
            observations.append(obs)
            actions.append(action)
            obs, _, terminated, truncated = sim.step(action)
            if terminated or truncated:
                break
        if len(actions) >= 10:
            found.append(p.Segment(np.stack(observations), np.stack(actions), start))
    return found


def status(session: zenoh.Session, env_id: str) -> dict[str, object]:
    replies = list(session.get(p.Keys().status(env_id, ANSWERER), timeout=10))
    message = p.decode(replies[0].ok.payload.to_bytes())  # type: ignore[union-attr]
    assert isinstance(message, p.AnswererStatus)
    return dict(message.details)


def reference_ratings(session: zenoh.Session, env_id: str, references: list[p.Segment], tag: str) -> list[int | None]:
    reply, _ = ask(session, env_id, "driver", p.RatingQuery(f"reference-{tag}", env_id, segments=tuple(references)))
    assert isinstance(reply, p.RatingReply), reply
    return list(reply.ratings)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--askers", type=int, default=8)
    parser.add_argument("--kill-every-s", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/calibration_cache"))
    parser.add_argument("--out", type=Path, default=Path("bench/results/oracle_soak.json"))
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="oracle-soak-"))
    state = work / "state"
    seed_calibration(args.cache_dir, state, args.env)
    port = free_port()
    command = processes.oracle_command(
        args.env,
        port=port,
        answerer_id=ANSWERER,
        expert_dir=SHIPPED_EXPERT_DIR,
        state_dir=state,
        extra=["--workers", str(args.workers), "--log-level", "WARNING"],
    )
    server = processes.spawn(command, log_path=work / "oracle.log", cwd=work)
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        processes.wait_until_answering(endpoint, args.env, answerer_id=ANSWERER, process=server, timeout_s=900)
        keep_calibration(args.cache_dir, state, args.env)
        randoms = random_segments(args.env, 200, 50, seed=0)
        experts = policy_segments(args.env, 200, 50, seed=0)
        hostile = hostile_queries(args.env, randoms)
        tally = Tally()
        with zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:
            # Ordinary traffic like the calibration set: random behaviour and the shipped policies'
            # own. Other traffic (random behaviour alone) displaces the whole window of 10,000 in
            # ten minutes, and the bins follow it, as the paper's online bins should.
            pool = [*randoms, *experts]
            references = [*randoms[:8], *experts[:8]]
            before_status = status(session, args.env)
            before_ratings = reference_ratings(session, args.env, references, "before")
            stop = threading.Event()
            askers = [
                threading.Thread(target=asker_loop, args=(i, endpoint, args.env, pool, hostile, stop, tally))
                for i in range(args.askers)
            ]
            for thread in askers:
                thread.start()
            started, kills = time.monotonic(), 0
            while time.monotonic() - started < args.duration_s:
                time.sleep(min(args.kill_every_s, args.duration_s - (time.monotonic() - started)))
                if time.monotonic() - started < args.duration_s and (pids := worker_pids(server.pid)):
                    os.kill(random.Random(kills).choice(pids), signal.SIGKILL)
                    kills += 1
                    print(
                        f"[{time.monotonic() - started:5.0f} s] killed a worker ({kills}); {dict(tally.counts)}",
                        flush=True,
                    )
            stop.set()
            for thread in askers:
                thread.join(timeout=TIMEOUT_S * 2)
            elapsed = time.monotonic() - started
            after_status = status(session, args.env)
            after_ratings = reference_ratings(session, args.env, references, "after")
        pairs = zip(before_ratings, after_ratings, strict=True)
        moved = [abs(a - b) for a, b in pairs if a is not None and b is not None]
        if max(moved, default=0) > 1:
            tally.mistake(f"reference ratings moved by {max(moved)} bins: {before_ratings} -> {after_ratings}")
        result = {
            "command": " ".join(["python -m bench.oracle_soak", *sys.argv[1:]]),
            "env": args.env,
            "askers": args.askers,
            "duration_s": round(elapsed, 1),
            "workers_killed": kills,
            "counts": dict(tally.counts),
            "wrong": tally.wrong[:20],
            "latency_ms": {
                t: {"p50": float(np.percentile(v, 50) * 1e3), "p99": float(np.percentile(v, 99) * 1e3), "n": len(v)}
                for t, v in sorted(tally.latencies.items())
            },
            "reference_ratings": {"before": before_ratings, "after": after_ratings},
            "rating_edges": {"before": before_status["rating_edges"], "after": after_status["rating_edges"]},
            **{
                key: after_status.get(key)
                for key in ("worker_restarts", "implausible_segments", "simulation_tasks_dropped")
            },
        }
    finally:
        stopping = time.monotonic()
        try:
            processes.stop(server)
            shutdown = f"exit 0 in {time.monotonic() - stopping:.1f} s after SIGTERM"
        except processes.ServerDidNotStop as error:
            shutdown = str(error)
    result["shutdown"] = shutdown
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    clean = not tally.counts.get("wrong") and not tally.counts.get("lost") and shutdown.startswith("exit 0")
    return 0 if clean else 1


if __name__ == "__main__":
    sys.exit(main())
