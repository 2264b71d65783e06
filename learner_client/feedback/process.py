"""The learner's feedback side in a process of its own: pool, planner, dispatcher, trainer, log.

Measured here: a Python thread training torch models beside SB3's loop halved the agent's steps/s
on two cores (GIL hand-offs, not CPU: 1340 -> 694 steps/s on Hopper), and a longer switch interval
did not help. So everything that is not stepping the agent runs in a spawned child process (never
forked: Zenoh must not be open across a fork) at a lower priority:

- the agent's process sends each recorded segment and its step count (``FeedbackSide``);
- the child keeps the segment pool, chooses and sends queries over Zenoh, logs them in SQLite,
  trains the reward models, evaluates them on held-out segments, and sends back each new model
  (weights as numpy arrays, with the standardisation to start from) and its counters.

The agent scores its steps with the last model received. Messages between the two are pickled
through ``multiprocessing`` pipes on this machine only; nothing pickled ever crosses the network.

The agent's process owns the child's life: it stops it in order with ``Stop`` (or kills it when that
takes too long). The child ignores SIGINT (a Ctrl-C reaches the whole process group: the agent's
process handles it), stops in order on a SIGTERM of its own, and exits at once when the agent's
process is gone, however it died, even by SIGKILL: nothing it holds is lost by that (the query log
is SQLite, whose committed writes survive a killed process, and pending queries are re-sent by a
resumed run).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch
import zenoh

from learner_client.config import LearnerConfig, RewardSource
from learner_client.feedback.dispatcher import DispatchConfig, QueryDispatcher
from learner_client.feedback.held_out import HeldOutEvaluation
from learner_client.feedback.planner import PlannedQuery, QueryPlanner
from learner_client.feedback.records import FeedbackStore, QueryStatus, item_count
from learner_client.feedback.selection import PROGRESS_DIR, TypeChooser, UncertaintyProgress
from learner_client.messages import (
    EncoderSpec,
    FeedbackStats,
    Finished,
    FromFeedback,
    ModelMessage,
    NewSegment,
    Ready,
    StepReached,
    Stop,
    ToFeedback,
    TypeChoiceMade,
    publish_message,
)
from learner_client.reward.joint import JointReward
from learner_client.reward.model import RewardNetConfig
from learner_client.reward.trainer import RewardTrainer, TrainerConfig
from learner_client.segments import RecordedSegment, SegmentPool, random_rollout_from
from network.trust import TrustedAnswerers
from network.zenoh_config import default_config_file, zenoh_config
from protocol.limits import MAX_ITEMS, MAX_SEGMENT_STEPS

log = logging.getLogger(__name__)

CHILD_NICE = 10
SHUTDOWN_S = 4.0
"""The child's orderly stop at most, after ``Stop`` or a SIGTERM: asks still in flight are abandoned
(they stay pending in the log) and a reward-training round ends early."""
ASKS_IN_FLIGHT_S = 2.0
"""Of ``SHUTDOWN_S``, the wait for asks in flight (a person may take minutes: the log keeps them)."""
STOP_TIMEOUT_S = 30.0
"""How long ``FeedbackSide.stop`` waits for the child's orderly stop before it kills it."""
PARENT_POLL_S = 0.5
"""How often the child looks whether the agent's process is still its parent."""
EXIT_PARENT_GONE = 3
"""The child's exit code when it left because the agent's process was gone."""
HELD_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def session_config(config: LearnerConfig) -> zenoh.Config:
    """The learner's Zenoh session: ``--connect``/``--listen`` over ``--zenoh-config`` (or $ZENOH_CONFIG)."""
    file = config.zenoh_config or default_config_file()
    return zenoh_config(config.mode, config.listen or None, config.connect or None, file=file)


def validate(config: LearnerConfig) -> None:
    """Check the feedback settings here, with their own message, rather than as a child that exits.

    Raises:
        ValueError: a bad type mix, cost, phase, schedule or query size, a Zenoh configuration that does
            not load, no endpoint to reach answerers by, or a bad ``--answerers`` entry.
    """
    session = session_config(config)
    reachable = any(json.loads(session.get_json(f"{side}/endpoints")) for side in ("connect", "listen"))
    if config.reward is RewardSource.LEARNED and not reachable:
        raise ValueError("give --connect (or --listen, or a --zenoh-config with endpoints) for the answerers, "
                         "or use --reward true")  # fmt: skip
    TrustedAnswerers.parse(config.answerers)
    TypeChooser(config.feedback_types, config.type_choice, config.type_mix, config.type_costs, floor=config.type_floor)
    config.schedule_for()
    for phase in config.type_phases:
        if unasked := set(phase.types) - set(config.feedback_types):
            raise ValueError(f"--type-phases names types this run does not ask for: {sorted(t.value for t in unasked)}")
    if not 1 <= config.items_per_query <= MAX_ITEMS:
        raise ValueError(f"items per query must be 1-{MAX_ITEMS} (the protocol's limit), got {config.items_per_query}")
    if not 1 <= config.segment_length <= MAX_SEGMENT_STEPS:
        raise ValueError(f"segment length must be 1-{MAX_SEGMENT_STEPS}, got {config.segment_length}")


# ---------------------------------------------------------------------------------------------
# the child


class _Child:
    """Everything the child process runs; built and driven by ``_child_main``."""

    def __init__(self, config: LearnerConfig, spec: EncoderSpec, outbox: Any) -> None:
        self.config, self.outbox = config, outbox
        self.pool = SegmentPool()
        # the child's own view, for selection
        self.joint_reward = JointReward.of(config)
        self.store = FeedbackStore(config.run_dir / "feedback.sqlite")
        self.session = zenoh.open(session_config(config))
        self.net_config = RewardNetConfig(hidden=config.reward_hidden, seed=config.seed)
        self.trainer = RewardTrainer(
            config.feedback_types,
            spec.build(),
            self.net_config,
            self.joint_reward,
            max_pairs=config.segment_length,
            reference=self.pool.recent_pairs,
            random_rollout=random_rollout_from(config.env_id, seed=config.seed),
            config=TrainerConfig(
                round_seconds=config.reward_round_s,
                seed=config.seed,
                gate_on_own_items=config.gate_on_own_items,
                gate_types=config.gate_types,
                shift_after_termination=config.shift_after_termination,
            ),
        )
        self.trainer.terminations_seen = self.store.has_termination()  # a resumed run has seen its agent fall
        for answered in self.store.answers():  # a resumed run learns from what it was told before
            self.trainer.inbox.put((answered.query, answered.reply))
        self.dispatcher = QueryDispatcher(
            self.session,
            config.env_id,
            self.store,
            on_answer=lambda q, r: self.trainer.inbox.put((q, r)),
            namespace=config.namespace,
            share=config.share_feedback,
            config=DispatchConfig(timeout_s=config.query_timeout_s, deadline_s=config.query_deadline_s),
            asker=asker_name(config.run_dir),
            trusted=TrustedAnswerers.parse(config.answerers),
        )
        for query in self.store.pending():
            self.dispatcher.resend(query, item_count(query))
        asked_before = {key: n for key, n in self.store.counts().items() if key[1] is not QueryStatus.FAILED}
        already = sum(asked_before.values())
        chooser = TypeChooser(
            config.feedback_types,
            config.type_choice,
            config.type_mix,
            config.type_costs,
            seed=config.seed,
            floor=config.type_floor,
        )
        self.planner = QueryPlanner(
            config.env_id,
            self.pool,
            config.schedule_for(),
            chooser,
            config.segment_choice,
            config.items_per_query,
            config.max_in_flight,
            self.dispatcher,
            self.joint_reward,
            already_asked=already,
            seed=config.seed,
            yields=self.trainer.yields if config.type_yield else None,
            phases=config.type_phases,
            progress=UncertaintyProgress(config.run_dir / PROGRESS_DIR) if config.type_progress else None,
        )
        for (feedback_type, _), n in asked_before.items():  # items asked per type, across a resume
            if feedback_type in self.planner.asked_per_type:
                self.planner.asked_per_type[feedback_type] += n
        self.evaluation = HeldOutEvaluation(self.joint_reward, self.pool.held_out_snapshot)
        self.trainer.after_publish.append(self.evaluation)
        self.trainer.after_publish.append(self._send_model)

    def _send_model(self) -> None:
        snapshot = self.joint_reward.snapshot
        stats = self.joint_reward.stats()
        if snapshot is None or stats is None:
            return
        models = [self.trainer.models[t] for t in snapshot.trained]
        self.outbox.put(
            ModelMessage(
                version=snapshot.version,
                trained=snapshot.trained,
                net_config=self.net_config,
                input_dim=snapshot.encoder.dim,
                states=tuple({k: v.detach().numpy().copy() for k, v in m.state_dict().items()} for m in models),
                encoder=snapshot.encoder.state(),
                stats_mean=stats.mean.copy(),
                stats_var=stats.var.copy(),
                stats_count=float(stats.count),
                gates=snapshot.gates,
                level=snapshot.level,
            )
        )
        self.outbox.put(self.stats())

    def stats(self) -> FeedbackStats:
        """The counters, the latest training round and the type choices made since the last call."""
        d = self.dispatcher.stats
        latencies = np.asarray(d.latencies_s[-500:]) * 1e3
        choices = tuple(_choice_message(planned) for planned in self.planner.take_planned())
        latest = self.trainer.latest_round
        return FeedbackStats(
            counts={t.value: n for t, n in self.trainer.counts().items()},
            unlabelled={t.value: ds.unlabelled for t, ds in self.trainer.datasets.items()},
            asked_items=self.planner.asked_items(),
            asked_per_type={t.value: n for t, n in self.planner.asked_per_type.items()},
            in_flight=self.dispatcher.pending(),
            sent=d.sent,
            answered=d.answered,
            failed_queries=d.failed,
            retries=d.retried,
            shared=d.shared,
            errors=dict(d.errors),
            latency_p50_ms=float(np.percentile(latencies, 50)) if len(latencies) else None,
            latency_p99_ms=float(np.percentile(latencies, 99)) if len(latencies) else None,
            correlation=dict(self.evaluation.latest),
            quality={t.value: q for t, q in self.trainer.quality.items() if q is not None},
            level_sources={} if self.trainer.level is None else self.trainer.level.levels(),
            version=self.trainer.version,
            rounds=len(self.trainer.rounds),
            rejected=self.trainer.rejected,
            planning_s=self.planner.planning_s,
            cpu_s=time.process_time(),
            training_cpu_s=self.trainer.cpu_s,
            planning_cpu_s=self.planner.planning_cpu_s,
            chosen={t.value: n for t, n in self.planner.chosen_per_type.items()},
            choices=choices,
            train_loss={} if latest is None else {t.value: v for t, v in latest.train_loss.items()},
            validation_loss={} if latest is None else {t.value: v for t, v in latest.validation_loss.items()},
            epochs={} if latest is None else {t.value: n for t, n in latest.epochs.items()},
            round_seconds=0.0 if latest is None else latest.seconds,
        )

    def run(self, inbox: Any, terminated: _Terminated) -> None:
        """Serve the agent's process until ``Stop`` or SIGTERM, then stop in order (``shut_down``)."""
        self.trainer.start()
        self.planner.start()
        last_stats = 0.0
        try:
            while not terminated.flag:
                message: ToFeedback | None = None
                with contextlib.suppress(queue.Empty):
                    message = inbox.get(timeout=0.5)
                if not self.take(message):
                    break
                if time.monotonic() - last_stats > 2.0:
                    last_stats = time.monotonic()
                    self.outbox.put(self.stats())
        finally:
            self.shut_down()

    def take(self, message: ToFeedback | None) -> bool:
        """Act on one message from the agent's process; False on ``Stop``."""
        match message:
            case NewSegment(recorded=recorded):
                self.pool.add(recorded)
                if recorded.terminated:  # the agent has fallen: a learnt shift now prices something
                    self.trainer.terminations_seen = True
            case StepReached(step=step):
                self.planner.request(step)
            case Stop():
                return False
        return True

    def shut_down(self) -> None:
        """Stop asking, take in the answers that arrived, send the last counters: within ``SHUTDOWN_S``."""
        deadline = time.monotonic() + SHUTDOWN_S

        def left(most: float = math.inf) -> float:
            return max(min(deadline - time.monotonic(), most), 0.1)

        self.planner.stop(timeout_s=left())
        self.dispatcher.close(timeout_s=left(ASKS_IN_FLIGHT_S))  # answers arriving meanwhile reach the inbox
        if self.trainer.stop(timeout_s=left()):  # else its round still runs: its data must not move under it
            self.trainer.ingest()
            self.evaluation()
        self.outbox.put(self.stats())
        self.session.close()
        self.store.close()
        self.outbox.put(Finished())


def _choice_message(planned: PlannedQuery) -> TypeChoiceMade:
    decision = planned.decision
    return TypeChoiceMade(
        step=planned.step,
        chosen=decision.chosen.value,
        items=planned.items,
        reason=decision.reason,
        uncertainties={t.value: u for t, u in decision.uncertainties.items()},
        weights={t.value: w for t, w in decision.weights.items()},
        scores={t.value: v for t, v in decision.scores.items()},
        progress={t.value: v for t, v in decision.progress.items()},
    )


class _Terminated:
    """Set by the child's SIGTERM handler (which must take no lock: it interrupts the main thread)."""

    def __init__(self) -> None:
        self.flag = False

    def __call__(self, _signum: int, _frame: FrameType | None) -> None:
        self.flag = True


def _child_main(config: LearnerConfig, spec: EncoderSpec, inbox: Any, outbox: Any, parent_pid: int) -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s feedback-side %(name)s: %(message)s")
    _exit_with_parent(parent_pid)
    terminated = _Terminated()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C to the group: the agent's process stops us
    signal.signal(signal.SIGTERM, terminated)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD_SIGNALS)  # held since the start (``_signals_held``)
    torch.set_num_threads(1)
    os.nice(CHILD_NICE)  # the agent's process wins a contended core
    child = _Child(config, spec, outbox)
    outbox.put(Ready())
    child.run(inbox, terminated)


def _exit_with_parent(parent_pid: int) -> None:
    """Exit this process as soon as ``parent_pid`` is no longer its parent (it died, by any signal).

    A watch on ``os.getppid()``, not ``PR_SET_PDEATHSIG``: that fires when the *thread* that started
    this process ends, not the process. The exit is ``os._exit``, with no cleanup that could hang on
    Zenoh or on a queue nobody reads any more.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        log.warning("the agent's process (pid %d) is gone: exiting; its pending queries stay in the log", parent_pid)
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        os._exit(EXIT_PARENT_GONE)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGTERM and SIGINT held back on this thread inside the block (delivered to it after).

    A process started inside inherits the mask: the child starts with both held, so a Ctrl-C to the
    whole group cannot kill it while it is still importing; ``_child_main`` installs its handlers,
    then lets them through.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, HELD_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


# ---------------------------------------------------------------------------------------------
# the agent's side


class FeedbackSide:
    """The agent process's handle on the feedback child.

    Args:
        config: the run's configuration.
        spec: the feature encoding of this environment.
        joint_reward: where received models are published (the agent scores with it).
    """

    def __init__(self, config: LearnerConfig, spec: EncoderSpec, joint_reward: JointReward) -> None:
        self.config, self.spec, self.joint_reward = config, spec, joint_reward
        validate(config)
        context = mp.get_context("spawn")
        self._to_child: Any = context.Queue()
        self._from_child: Any = context.Queue()
        self._process = context.Process(
            target=_child_main,
            args=(config, spec, self._to_child, self._from_child, os.getpid()),
            name="feedback-side",
            daemon=True,
        )
        self.stats = FeedbackStats()
        self.choices: list[TypeChoiceMade] = []
        """Every type choice the child reported, oldest first (``FeedbackStats.choices`` of each message)."""
        self.models_received = 0
        self.last_model: ModelMessage | None = None
        self.died = False
        """The child exited before it was asked to: training goes on with the last model received."""
        self._done = False  # its last message (``Finished``) came
        self._started = False
        self._ready = False
        self._stop_sent = False
        self._stopped = False

    def start(self, timeout_s: float = 120.0, cancelled: Callable[[], bool] = lambda: False) -> bool:
        """Start the child and wait until it is ready (its Zenoh session is open).

        Returns:
            True once it is ready; False if ``cancelled()`` became true first (a stop was asked for:
            ``stop`` then ends the child, ready or not).

        Raises:
            RuntimeError: the child exited, or was not ready within ``timeout_s``.
        """
        with _signals_held():
            self._process.start()
        self._started = True
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cancelled():
                return False
            try:
                message = self._from_child.get(timeout=0.2)
            except queue.Empty:
                if not self._process.is_alive():
                    raise RuntimeError(f"the feedback process exited with code {self._process.exitcode}") from None
                continue
            if isinstance(message, Ready):
                self._ready = True
                return True
        raise RuntimeError(f"the feedback process was not ready within {timeout_s} s")

    def add_segment(self, recorded: RecordedSegment) -> None:
        if self._listening():  # a child that reads nothing would fill its pipe and block this process
            self._to_child.put(NewSegment(recorded))

    def request(self, step: int) -> None:
        if self._listening():
            self._to_child.put(StepReached(step))

    def _listening(self) -> bool:
        return not (self.died or self._done or self._stop_sent)

    def ask_to_stop(self) -> None:
        """Send ``Stop`` now, without waiting (``stop`` waits): the child then stops while this
        process finishes its own work. Safe from another thread; sent once."""
        if self._started and not self._stop_sent:
            self._stop_sent = True
            self._to_child.put(Stop())

    def poll(self) -> int:
        """Take what the child sent (models are published at once); return the models received."""
        alive = self._process.is_alive()  # before reading: a child that exited has sent all it will
        received = self._drain()
        if self._started and not alive and not self.died and not self._stop_sent:
            self.died = True
            self._to_child.cancel_join_thread()  # nothing will read what is still buffered
            if self._done:
                log.warning("the feedback process stopped on its own (SIGTERM?): no more feedback; training "
                            "goes on with the last reward model received")  # fmt: skip
            else:
                log.error("the feedback process exited unexpectedly (code %s): no more feedback; training goes "
                          "on with the last reward model received", self._process.exitcode)  # fmt: skip
        return received

    def publish(self, message: ModelMessage) -> None:
        """Score with ``message``'s models from now on (also used to restore a resumed run's)."""
        publish_message(self.joint_reward, message, self.spec)
        self.last_model = message

    def _drain(self) -> int:
        received = 0
        while True:
            try:
                received += self._handle(self._from_child.get_nowait())
            except queue.Empty:
                return received

    def _handle(self, message: FromFeedback) -> int:
        match message:
            case ModelMessage():
                self.publish(message)
                self.models_received += 1
                return 1
            case FeedbackStats():
                self.stats = message
                self.choices.extend(message.choices)
            case Finished():
                self._done = True
        return 0

    def stop(self, timeout_s: float = STOP_TIMEOUT_S, deadline: Callable[[], float] = lambda: math.inf) -> None:
        """Ask the child to finish in order (pending queries stay in the log) and take its last
        counters; kill it if it is still there after ``timeout_s`` or at ``deadline()``, whichever
        comes first (``time.monotonic()``'s clock, read again while waiting: a stop request can bring
        it forward). A child that never became ready is killed at once: it has done nothing yet that
        an orderly stop would keep. Once stopped, stopping again does nothing."""
        if self._stopped or not self._started:
            self._stopped = True
            return
        self._stopped = True
        give_up_at = time.monotonic() + timeout_s if self._ready else -math.inf
        if self._ready and self._process.is_alive() and not self._done:
            self.ask_to_stop()
        while self._process.is_alive() and time.monotonic() < min(give_up_at, deadline()):
            if self._done:  # its last message came: it is exiting
                self._process.join(timeout=0.2)
                continue
            with contextlib.suppress(queue.Empty):
                self._handle(self._from_child.get(timeout=0.2))
        if self._process.is_alive():  # never read its pipe after this: it may die halfway through a message
            if self._ready:
                log.warning("the feedback process did not stop in time: killing it (pending queries stay in the log)")
            self._process.kill()
            self._process.join(timeout=5.0)
        else:
            self._drain()  # a child flushes its pipe before it exits
            self._process.join(timeout=1.0)
        self._to_child.cancel_join_thread()  # nothing reads it any more: never wait on it at exit


def asker_name(run_dir: Path) -> str:
    """This run's name towards answerers: the same across restarts of the run, another for another
    run directory (``learner-`` and 8 hex digits of its absolute path)."""
    return "learner-" + hashlib.sha1(str(run_dir.resolve()).encode()).hexdigest()[:8]
