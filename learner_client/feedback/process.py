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
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import time
from typing import Any

import numpy as np
import torch
import zenoh

from learner_client.config import LearnerConfig
from learner_client.feedback.dispatcher import DispatchConfig, QueryDispatcher
from learner_client.feedback.held_out import HeldOutEvaluation
from learner_client.feedback.planner import QueryPlanner
from learner_client.feedback.records import FeedbackStore, QueryStatus, item_count
from learner_client.feedback.selection import TypeChooser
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
    snapshot_from,
)
from learner_client.reward.joint import JointReward
from learner_client.reward.model import RewardNetConfig
from learner_client.reward.trainer import RewardTrainer, TrainerConfig
from learner_client.segments import RecordedSegment, SegmentPool, random_rollout_from
from network.zenoh_config import zenoh_config
from protocol.limits import MAX_ITEMS, MAX_SEGMENT_STEPS

log = logging.getLogger(__name__)

CHILD_NICE = 10


def validate(config: LearnerConfig) -> None:
    """Check the feedback settings here, with their own message, rather than as a child that exits.

    Raises:
        ValueError: a bad type mix, cost, schedule or query size.
    """
    TypeChooser(config.feedback_types, config.type_choice, config.type_mix, config.type_costs)
    config.schedule_for()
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
        self.joint_reward = JointReward(config.combination, config.reward_shift, config.gate_by_validation)
        self.store = FeedbackStore(config.run_dir / "feedback.sqlite")
        self.session = zenoh.open(zenoh_config("peer", listen=config.listen, connect=config.connect))
        self.net_config = RewardNetConfig(hidden=config.reward_hidden, seed=config.seed)
        self.trainer = RewardTrainer(
            config.feedback_types,
            spec.build(),
            self.net_config,
            self.joint_reward,
            max_pairs=config.segment_length,
            reference=self.pool.recent_pairs,
            random_rollout=random_rollout_from(config.env_id, seed=config.seed),
            config=TrainerConfig(round_seconds=config.reward_round_s, seed=config.seed),
        )
        for answered in self.store.answers():  # a resumed run learns from what it was told before
            self.trainer.inbox.put((answered.query, answered.reply))
        self.dispatcher = QueryDispatcher(
            self.session,
            config.env_id,
            self.store,
            on_answer=lambda q, r: self.trainer.inbox.put((q, r)),
            namespace=config.namespace,
            share=config.share_feedback,
            config=DispatchConfig(timeout_s=config.query_timeout_s),
        )
        for query in self.store.pending():
            self.dispatcher.resend(query, item_count(query))
        already = sum(n for (_, status), n in self.store.counts().items() if status is not QueryStatus.FAILED)
        chooser = TypeChooser(
            config.feedback_types, config.type_choice, config.type_mix, config.type_costs, seed=config.seed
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
        )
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
            )
        )
        self.outbox.put(self.stats())

    def stats(self) -> FeedbackStats:
        d = self.dispatcher.stats
        latencies = np.asarray(d.latencies_s[-500:]) * 1e3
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
            version=self.trainer.version,
            rounds=len(self.trainer.rounds),
            rejected=self.trainer.rejected,
            planning_s=self.planner.planning_s,
        )

    def run(self, inbox: Any) -> None:
        self.trainer.start()
        self.planner.start()
        last_stats = 0.0
        parent = mp.parent_process()
        try:
            while True:
                message: ToFeedback | None = None
                try:
                    message = inbox.get(timeout=1.0)
                except queue.Empty:
                    if parent is not None and not parent.is_alive():
                        log.warning("the agent's process is gone: stopping")
                        break
                match message:
                    case NewSegment(recorded=recorded):
                        self.pool.add(recorded)
                    case StepReached(step=step):
                        self.planner.request(step)
                    case Stop():
                        break
                if time.monotonic() - last_stats > 2.0:
                    last_stats = time.monotonic()
                    self.outbox.put(self.stats())
        finally:
            self.planner.stop()
            self.dispatcher.close()  # answers still arriving go to the trainer's inbox first
            self.trainer.stop()
            self.trainer.ingest()
            self.evaluation()
            self.outbox.put(self.stats())
            self.session.close()
            self.store.close()
            self.outbox.put(Finished())


def _child_main(config: LearnerConfig, spec: EncoderSpec, inbox: Any, outbox: Any) -> None:
    torch.set_num_threads(1)
    os.nice(CHILD_NICE)  # the agent's process wins a contended core
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s feedback-side %(name)s: %(message)s")
    child = _Child(config, spec, outbox)
    outbox.put(Ready())
    child.run(inbox)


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
            target=_child_main, args=(config, spec, self._to_child, self._from_child), name="feedback-side", daemon=True
        )
        self.stats = FeedbackStats()
        self.models_received = 0
        self.last_model: ModelMessage | None = None
        self.died = False
        """The child exited before it was asked to: training goes on with the last model received."""
        self._done = False

    def start(self, timeout_s: float = 120.0) -> None:
        """Start the child and wait until it is ready (its Zenoh session is open)."""
        self._process.start()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                message = self._from_child.get(timeout=1.0)
            except queue.Empty:
                if not self._process.is_alive():
                    raise RuntimeError(f"the feedback process exited with code {self._process.exitcode}") from None
                continue
            if isinstance(message, Ready):
                return
        raise RuntimeError(f"the feedback process was not ready within {timeout_s} s")

    def add_segment(self, recorded: RecordedSegment) -> None:
        if not self.died:  # a dead child reads nothing: its pipe would fill and block this process
            self._to_child.put(NewSegment(recorded))

    def request(self, step: int) -> None:
        if not self.died:
            self._to_child.put(StepReached(step))

    def poll(self) -> int:
        """Take what the child sent (models are published at once); return the models received."""
        received = 0
        if not self.died and not self._done and not self._process.is_alive():
            self.died = True
            self._to_child.cancel_join_thread()  # nothing will read what is still buffered
            log.error(
                "the feedback process exited unexpectedly (code %s): no more feedback; training goes on "
                "with the last reward model received",
                self._process.exitcode,
            )
        while True:
            try:
                message = self._from_child.get_nowait()
            except queue.Empty:
                return received
            received += self._handle(message)

    def publish(self, message: ModelMessage) -> None:
        """Score with ``message``'s models from now on (also used to restore a resumed run's)."""
        self.joint_reward.publish_with_stats(
            snapshot_from(message, self.spec), message.stats_mean, message.stats_var, message.stats_count
        )
        self.last_model = message

    def _drain(self) -> None:
        while True:
            try:
                self._handle(self._from_child.get_nowait())
            except queue.Empty:
                return

    def _handle(self, message: FromFeedback) -> int:
        match message:
            case ModelMessage():
                self.publish(message)
                self.models_received += 1
                return 1
            case FeedbackStats():
                self.stats = message
            case Finished():
                self._done = True
        return 0

    def stop(self, timeout_s: float = 90.0) -> None:
        """Ask the child to finish (pending queries stay in the log), take its last counters."""
        if self._done or self.died or not self._process.is_alive():
            if not self._done:
                self._to_child.cancel_join_thread()
            self._drain()
            self._process.join(timeout=5)
            return
        self._to_child.put(Stop())
        deadline = time.monotonic() + timeout_s
        while (
            not self._done
            and time.monotonic() < deadline
            and (self._process.is_alive() or not self._from_child.empty())
        ):
            try:
                self._handle(self._from_child.get(timeout=0.5))
            except queue.Empty:
                continue
        self._process.join(timeout=max(deadline - time.monotonic(), 1.0))
        if not self._done:
            self._to_child.cancel_join_thread()
        if self._process.is_alive():
            log.warning("the feedback process did not stop within %s s; terminating it", timeout_s)
            self._process.terminate()
            self._process.join(5)
