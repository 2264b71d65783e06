"""Continuous reward-model training in a background thread, never on the agent's path.

The thread takes answered queries from an inbox, turns them into labelled items, trains every type
that has data (bounded in epochs and seconds, with early stopping on held-out items), and publishes
a frozen copy to the ``JointReward`` that the planner selects with and that is shipped to the agent's
process. It runs in the learner's feedback process, not beside the SB3 loop: in one process the two
halved the agent's speed (``feedback_process.py`` says how that was measured).
"""

from __future__ import annotations

import copy
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from common.threads import lower_priority
from learner_client.reward.joint import JointReward, RewardSnapshot, reference_stats
from learner_client.reward.labels import RandomRollout, TypeDataset, labelled_items
from learner_client.reward.level import LevelFit, fit_level
from learner_client.reward.losses import preference_loss, regression_loss, set_values
from learner_client.reward.model import FeatureEncoder, MaskedMLP, RewardNetConfig, TypedRewardNet
from learner_client.reward.validation import gates, validation_quality
from protocol import FeedbackType, Query, Reply
from protocol.kinds import AGENT_SEGMENT_TYPES, answered_items

log = logging.getLogger(__name__)

ReferencePairs = Callable[[], tuple[np.ndarray, np.ndarray]]
"""Recent agent (observations, actions): the encoder is fitted on them and each published model's
standardisation starts from its predictions on them."""


@dataclass(frozen=True)
class TrainerConfig:
    """Optimisation of the reward models (paper: Adam, weight decay 1e-2, batch 128, early stopping).

    The learning rate is 3e-4 rather than the paper's offline 1e-5: online, a model must follow
    new feedback within seconds.
    """

    batch_size: int = 128
    learning_rate: float = 3e-4
    weight_decay: float = 1e-2
    max_epochs: int = 50
    patience: int = 5
    round_seconds: float = 10.0
    """Wall-clock bound of one training round (all types)."""
    validation_every: int = 5
    """Every n-th item of a type is held out for early stopping (once it has 2n items)."""
    gate_on_own_items: bool = True
    """Whether a type's validation gate also counts its own held-out items (``validation_quality``)."""
    gate_types: tuple[FeedbackType, ...] = AGENT_SEGMENT_TYPES
    """The types whose items the gates are measured on (``validation_quality``'s ``on``; the learner's default);
    a run that asks none of them measures them on every type's items."""
    shift_after_termination: bool = True
    """With a learnt shift, fit it only once an episode has been seen to end by termination
    (``RewardTrainer.terminations_seen``; the fixed shift is paid meanwhile, ``JointReward.shift_for``): where none
    ends so (HalfCheetah-v5) the level prices nothing, and fitted from descriptions alone it drifted 1.3-3.3 std
    between snapshots (diagnosis.md H9k)."""
    seed: int = 0


@dataclass
class RoundStats:
    """What one training round did, per type: epochs run, train and validation loss."""

    version: int
    seconds: float
    epochs: dict[FeedbackType, int] = field(default_factory=dict)
    train_loss: dict[FeedbackType, float] = field(default_factory=dict)
    validation_loss: dict[FeedbackType, float] = field(default_factory=dict)
    quality: dict[FeedbackType, float | None] = field(default_factory=dict)
    """Each trained type's agreement with all the feedback it did not train on (``validation.py``)."""


class RewardTrainer:
    """Trains the reward models of ``types`` from answered queries and publishes them.

    Args:
        types: the feedback types this run learns from.
        encoder: feature encoding (its standardisation is fitted here).
        net_config: shape of every type's model (type ``i`` is seeded ``seed + i``).
        joint_reward: where snapshots are published.
        max_pairs: longest labelled set (the segment length).
        reference: recent agent pairs.
        random_rollout: random behaviour from a start state (for demonstrations).
        config: optimisation settings.
    """

    def __init__(
        self,
        types: tuple[FeedbackType, ...],
        encoder: FeatureEncoder,
        net_config: RewardNetConfig,
        joint_reward: JointReward,
        max_pairs: int,
        reference: ReferencePairs,
        random_rollout: RandomRollout | None,
        config: TrainerConfig = TrainerConfig(),
    ) -> None:
        self.types, self.encoder, self.joint_reward = types, encoder, joint_reward
        self.reference, self.random_rollout, self.config = reference, random_rollout, config
        self.datasets = {t: TypeDataset(t, max_pairs, encoder.dim) for t in types}
        self.models = {
            t: MaskedMLP(encoder.dim, replace(net_config, seed=net_config.seed + i)) for i, t in enumerate(types)
        }
        # one optimiser per type: a shared one would move every type's weights by its momentum
        self.optimizers = {
            t: torch.optim.AdamW(m.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
            for t, m in self.models.items()
        }
        self.inbox: queue.Queue[tuple[Query, Reply]] = queue.Queue()
        self.version = 0
        self.rounds: list[RoundStats] = []
        self.rejected = 0
        """Replies that could not be turned into items (logged)."""
        self.answered: dict[FeedbackType, int] = dict.fromkeys(types, 0)
        """Items answered per type, labelled or not (a description's one item trains one item per cluster)."""
        self._rng = np.random.default_rng(config.seed)
        self._fitted_at = 0
        self.quality: dict[FeedbackType, float | None] = {}
        """The latest round's validation quality per trained type."""
        self._trained_sizes: dict[FeedbackType, int] = {}
        self.level: LevelFit | None = None
        """The latest fit of the shift and its sources (``--learn-shift`` only)."""
        self._last_level: float | None = None
        self.terminations_seen = False
        """Whether a segment of the agent's has ended its episode by termination (set by the feedback process, from
        its segments and, on resume, its store): the learnt shift is fitted only then (``shift_after_termination``)."""
        self.after_publish: list[Callable[[], None]] = []
        """Run in this thread after each publication (held-out evaluation, replay relabelling)."""
        self.cpu_s = 0.0
        """CPU time of the background training thread so far (rounds, validation, publication)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the background loop ---------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="reward-trainer", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> bool:
        """End the background loop (a round in progress ends after its current epoch); False if it
        is still running after ``timeout_s``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            return not self._thread.is_alive()
        return True

    def _run(self) -> None:
        torch.set_num_threads(1)
        lower_priority()
        cpu_at_start = time.thread_time()
        while not self._stop.is_set():
            self.cpu_s = time.thread_time() - cpu_at_start
            try:
                self.ingest(block_s=0.5)
                if self.has_new_data():
                    self.train_round()
            except Exception:  # a bad batch must not kill training for the rest of the run
                log.exception("reward training round failed")
                time.sleep(1.0)

    # -- steps, callable directly (tests, resume) -------------------------------------------
    def ingest(self, block_s: float = 0.0) -> int:
        """Move answered queries from the inbox into the datasets; return the items added."""
        added = 0
        deadline = time.monotonic() + block_s
        while True:
            try:
                timeout = max(deadline - time.monotonic(), 0.0)
                query, reply = (
                    self.inbox.get(timeout=timeout) if timeout > 0 and added == 0 else self.inbox.get_nowait()
                )
            except queue.Empty:
                return added
            added += self.add(query, reply)

    def add(self, query: Query, reply: Reply) -> int:
        """Add one answered query's items (0 if its type is not learned here or it is malformed)."""
        dataset = self.datasets.get(query.feedback_type)
        if dataset is None:
            return 0
        try:
            added = dataset.add(labelled_items(query, reply, self.encoder, self.random_rollout))
        except (ValueError, KeyError) as error:
            self.rejected += 1
            log.warning("reply %s to %s not used: %s", reply.query_id, query.feedback_type.value, error)
            return 0
        self.answered[query.feedback_type] += len(answered_items(reply))
        return added

    def has_new_data(self) -> bool:
        return any(len(d) != self._trained_sizes.get(t, 0) for t, d in self.datasets.items())

    def train_round(self) -> RoundStats:
        """Train every type with data (bounded), publish a snapshot, and return what was done."""
        started = time.monotonic()
        self._maybe_fit_encoder()
        mean = torch.from_numpy(self.encoder.mean)
        std = torch.from_numpy(self.encoder.std)
        deadline = started + self.config.round_seconds
        stats = RoundStats(version=self.version + 1, seconds=0.0)
        trained: list[FeedbackType] = []
        types_with_data = [t for t, d in self.datasets.items() if len(d)]
        for i, feedback_type in enumerate(types_with_data):
            share = (deadline - time.monotonic()) / (len(types_with_data) - i)  # the time left, split fairly
            data = {k: torch.from_numpy(v) for k, v in self.datasets[feedback_type].arrays().items()}
            self._trained_sizes[feedback_type] = len(data["y"])
            epochs, train_loss, val_loss = self._train_type(feedback_type, data, mean, std, time.monotonic() + share)
            stats.epochs[feedback_type] = epochs
            stats.train_loss[feedback_type] = train_loss
            if val_loss is not None:
                stats.validation_loss[feedback_type] = val_loss
            trained.append(feedback_type)
        if not trained:  # nothing published: the version stays that of the latest snapshot
            stats.version, stats.seconds = self.version, time.monotonic() - started
            return stats
        self.version += 1
        stacked = TypedRewardNet([self.models[t] for t in trained]).eval()
        stats.quality = self._validate(stacked, tuple(trained))
        self.quality = stats.quality
        type_gates = tuple(float(g) for g in gates(stats.quality, tuple(trained)))
        snapshot = RewardSnapshot(self.version, stacked, copy.deepcopy(self.encoder), tuple(trained), type_gates)
        reference_obs, reference_actions = self.reference()
        standardisation = reference_stats(snapshot, reference_obs, reference_actions)
        if self.joint_reward.learn_shift and (self.terminations_seen or not self.config.shift_after_termination):
            self.level = fit_level(self.joint_reward.combined_raw(snapshot, standardisation),
                                   {t: d.arrays() for t, d in self.datasets.items() if t in trained})  # fmt: skip
            # An agent that stops falling stops sending segments cut short: it keeps the last level identified
            # (in std, much the same from one snapshot to the next) rather than going back to none, which would
            # teach it to fall again.
            if self.level.level is not None:
                self._last_level = self.level.level
            snapshot = replace(snapshot, level=self._last_level)
        self.joint_reward.publish_with_stats(snapshot, standardisation.mean, standardisation.var,
                                             standardisation.count)  # fmt: skip
        for hook in self.after_publish:
            hook()
        stats.seconds = time.monotonic() - started
        self.rounds.append(stats)
        return stats

    def _validate(self, stacked: TypedRewardNet, trained: tuple[FeedbackType, ...]) -> dict[FeedbackType, float | None]:
        """Every trained model's agreement with the feedback it did not train on."""
        datasets = {t: d.arrays() for t, d in self.datasets.items() if len(d)}
        held_out = {t: self._holdout(len(a["y"])) for t, a in datasets.items()}
        on = self.config.gate_types if set(self.config.gate_types) & set(self.types) else None
        return validation_quality(stacked, trained, datasets, held_out, self.encoder.mean, self.encoder.std,
                                  own_items=self.config.gate_on_own_items, on=on)  # fmt: skip

    def _holdout(self, n: int) -> np.ndarray:
        """Which of a type's ``n`` items its model does not train on: every ``validation_every``-th,
        once there are two of them (early stopping watches them)."""
        every = self.config.validation_every
        return np.arange(n) % every == every - 1 if n >= 2 * every else np.zeros(n, dtype=bool)

    def _maybe_fit_encoder(self) -> None:
        """Fit the standardisation on the first round and whenever the data has doubled since
        (refitting every round would move the inputs under the warm-started models)."""
        total = sum(len(d) for d in self.datasets.values())
        if self._fitted_at and total < 2 * self._fitted_at:
            return
        observations, actions = self.reference()
        raw = [self.encoder.raw(observations, actions)] if len(observations) else []
        for dataset in self.datasets.values():
            arrays = dataset.arrays()
            for x, w in (("x1", "w1"), ("x2", "w2")):
                if x in arrays and len(arrays[x]):
                    raw.append(arrays[x][arrays[w] > 0][:20_000])
        if raw:
            self.encoder.fit(np.concatenate(raw))
            self._fitted_at = max(total, 1)

    def _train_type(
        self,
        feedback_type: FeedbackType,
        data: dict[str, torch.Tensor],
        mean: torch.Tensor,
        std: torch.Tensor,
        deadline: float,
    ) -> tuple[int, float, float | None]:
        """Epochs of minibatch training of one type, early-stopped on held-out items; the best
        weights (by validation loss) are kept. Returns (epochs, last train loss, best val loss)."""
        model, optimizer = self.models[feedback_type], self.optimizers[feedback_type]
        holdout = self._holdout(len(data["y"]))
        train_idx, val_idx = np.flatnonzero(~holdout), np.flatnonzero(holdout)
        best_val, best_state, stale, epochs, train_loss = float("inf"), None, 0, 0, float("nan")
        model.train()
        for epochs in range(1, self.config.max_epochs + 1):  # noqa: B007  (epochs is reported)
            train_loss = self._epoch(model, optimizer, data, train_idx, mean, std)
            if len(val_idx):
                with torch.no_grad():
                    val = float(self._loss(model, data, val_idx, mean, std, all_masks=True))
                if val < best_val - 1e-6:
                    best_val, stale = val, 0
                    best_state = {k: v.clone() for k, v in model.state_dict().items()}
                else:
                    stale += 1
                if stale >= self.config.patience:
                    break
            if time.monotonic() > deadline or self._stop.is_set():  # stopping: keep what was learnt so far
                break
        if best_state is not None:
            model.load_state_dict(best_state)
        model.eval()
        return epochs, train_loss, (best_val if len(val_idx) else None)

    def _epoch(
        self,
        model: MaskedMLP,
        optimizer: torch.optim.Optimizer,
        data: dict[str, torch.Tensor],
        indices: np.ndarray,
        mean: torch.Tensor,
        std: torch.Tensor,
    ) -> float:
        masks = model.n_masks
        order = self._rng.permutation(indices)
        size = max(self.config.batch_size // masks * masks, masks)
        losses = []
        for start in range(0, len(order), size):
            batch = order[start : start + size]
            if len(batch) % masks:  # every mask gets the same number of items: top up at random
                batch = np.concatenate([batch, self._rng.choice(indices, masks - len(batch) % masks)])
            loss = self._loss(model, data, batch, mean, std, all_masks=False)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        return float(np.mean(losses)) if losses else float("nan")

    def _loss(
        self,
        model: MaskedMLP,
        data: dict[str, torch.Tensor],
        batch: np.ndarray,
        mean: torch.Tensor,
        std: torch.Tensor,
        all_masks: bool,
    ) -> torch.Tensor:
        """The type's loss on ``batch``: in training each item goes through one mask (the batch is
        split across masks, as Masksembles trains); for validation through all, averaged."""
        index = torch.from_numpy(batch)
        y = data["y"][index]

        def values(x_key: str, w_key: str) -> torch.Tensor:
            x = (data[x_key][index] - mean) / std  # (B, P, d)
            w = data[w_key][index]
            masks = model.n_masks
            if all_masks:
                rewards = model(x.reshape(1, -1, x.shape[-1]).expand(masks, -1, -1))
                return set_values(rewards.reshape(masks, *w.shape), w).mean(dim=0)
            grouped = x.reshape(masks, -1, x.shape[-1])  # item i goes through mask i // (B / M)
            rewards = model(grouped).reshape(w.shape)
            return set_values(rewards, w)

        if "x2" in data:
            return preference_loss(values("x1", "w1"), values("x2", "w2"), y)
        return regression_loss(values("x1", "w1"), y)

    @property
    def latest_round(self) -> RoundStats | None:
        """The latest round that published a model (its per-type losses and epochs), or None before it."""
        return self.rounds[-1] if self.rounds else None

    def counts(self) -> dict[FeedbackType, int]:
        """Labelled items per learned type."""
        return {t: len(d) for t, d in self.datasets.items()}

    def yields(self) -> dict[FeedbackType, float]:
        """Training items per answered item, per type answered so far: one for a labelled segment or
        pair, the clusters it covers for a description (~20 on HalfCheetah-v5), less where answers
        carry no label (a correction that found nothing better)."""
        return {t: len(self.datasets[t]) / n for t, n in self.answered.items() if n}
