"""Everything a learner run is configured by: the ``learner-client`` options are generated from
``LearnerConfig`` (each field's default, type and docstring), and ``--config FILE`` reads the same
names from TOML. A leaf module: the enums the implementation switches on are defined here."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from common.settings import option
from protocol import FeedbackType
from protocol.kinds import AGENT_SEGMENT_TYPES, feedback_type_names, parse_feedback_types

REWARD_SHIFT = 2.0
"""Added to the joint reward (in standardised units), so that it is almost always positive. Standardised
rewards have mean 0, and the models' offset is arbitrary (Bradley-Terry is shift-invariant). In environments
that end an episode on failure (Hopper, Walker2d, Ant, Humanoid, highway-env crashes), a mostly negative reward
teaches the agent to end its episodes: measured here, Hopper PPO on the unshifted mix reached a true return of 56
where the true reward gave 382 at 200k steps. A positive shift means being alive is worth something, as it is
under all ten environments' own rewards. In the others (no termination) the shift changes nothing. It used to be
clipped at 0 as well (``--reward-clip``), so that no step paid less than dying; but then every step scored below
-2 std paid the same 0, a policy that drifted there had no gradient out, and on HalfCheetah-v5 the agent's-items
gates' sampled actions got stuck there in a tilted pose. Unclipped, the same config ran level at expert pace, and
on Walker2d-v5 no agent learned to fall (diagnosis.md H9g)."""


LOG_INTERVAL = 2048
"""Environment steps between log rows by default: a 20k-step run writes 10 rows, 1M steps 489 (one row per
PPO update would be 3 rows for 20k steps of 4 x 2048-step rollouts)."""


QUERY_DEADLINE_S = 3600.0
"""How long an unanswered query is asked again before it fails. Long, so that an oracle's restart
or outage costs only latency (a failed query's items would be asked anew, about other segments);
finite, so that queries of an answerer gone for good free their in-flight slots and budget."""


class Combination(StrEnum):
    """How the joint reward combines the standardised per-type predictions."""

    MEAN = "mean"
    """Their plain mean."""
    INVERSE_VARIANCE = "inverse_variance"
    """Weighted by each type's inverse (standardised) variance over its masks."""


class TypeChoice(StrEnum):
    """Which feedback type the next query asks for."""

    RANDOM = "random"
    ROUND_ROBIN = "round_robin"
    MIX = "mix"
    """Drawn with the ``type_mix`` weights."""
    UNCERTAINTY = "uncertainty"
    """The type whose model is least certain about the pool, per unit of ``type_costs``."""


class SegmentChoice(StrEnum):
    """Which recorded segments a query asks about."""

    RANDOM = "random"
    DISAGREEMENT = "disagreement"
    """Those the type's masks disagree most about."""


def parse_weights(text: str) -> dict[FeedbackType, float]:
    """``rating=2,comparison=1`` as a weight per feedback type."""
    weights: dict[FeedbackType, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        try:
            weights[FeedbackType(name.strip())] = float(value)
        except ValueError:
            raise ValueError(f"expected type=weight pairs like rating=2,comparison=1, got {part!r}") from None
    return weights


def _show_weights(weights: dict[FeedbackType, float]) -> dict[str, float]:
    return {t.value: w for t, w in weights.items()}


@dataclass(frozen=True)
class TypePhase:
    """From ``start`` (a fraction of the run's steps) on, only ``types`` are asked (until the next phase)."""

    start: float
    types: tuple[FeedbackType, ...]


def parse_type_phases(text: str) -> tuple[TypePhase, ...]:
    """``0.3:description;0.8:description,comparison`` as phases, each from its fraction of the run on.

    Raises:
        ValueError: a part without ``fraction:types``, a fraction outside (0, 1) or not increasing,
            or an unknown type.
    """
    phases: list[TypePhase] = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        start, colon, names = part.partition(":")
        try:
            fraction = float(start)
        except ValueError:
            fraction = math.nan
        if not colon or not 0 < fraction < 1 or (phases and fraction <= phases[-1].start):
            raise ValueError(f"expected phases like 0.3:description;0.8:description,comparison with increasing "
                             f"fractions in (0, 1), got {part!r}")  # fmt: skip
        phases.append(TypePhase(fraction, parse_feedback_types(names)))
    return tuple(phases)


def _show_type_phases(phases: tuple[TypePhase, ...]) -> str:
    return ";".join(f"{p.start:g}:{','.join(t.value for t in p.types)}" for p in phases)


class RewardSource(StrEnum):
    """What the agent is trained on."""

    LEARNED = "learned"
    """The joint learned reward (the point of the project)."""
    TRUE = "true"
    """The environment's own reward: the baseline, no feedback asked."""


class ScheduleKind(StrEnum):
    """How the feedback budget is spread over the run."""

    UNIFORM = "uniform"
    """The budget after the initial batch is spread evenly over the run."""
    DECREASING = "decreasing"
    """Front-loaded: the asked count grows with the square root of progress."""


@dataclass(frozen=True)
class FeedbackSchedule:
    """How many feedback items should have been asked after ``step`` environment steps.

    Args:
        budget: items over the whole run.
        total_timesteps: the run's length.
        initial_fraction: share of the budget asked at once, before the first policy update.
        kind: how the rest is spread.

    Raises:
        ValueError: a negative budget, a run of no steps, a fraction outside [0, 1] or an unknown kind.
    """

    budget: int
    total_timesteps: int
    initial_fraction: float = 0.1
    kind: ScheduleKind = ScheduleKind.UNIFORM

    def __post_init__(self) -> None:
        if self.budget < 0 or self.total_timesteps <= 0 or not 0.0 <= self.initial_fraction <= 1.0:
            raise ValueError(
                f"a schedule needs budget >= 0, total_timesteps > 0 and initial_fraction in [0, 1], got {self}"
            )
        # "decreasing" == DECREASING but is not DECREASING: coerce, or a string kind would run uniform
        object.__setattr__(self, "kind", ScheduleKind(self.kind))

    def target(self, step: int) -> int:
        initial = round(self.budget * self.initial_fraction)
        progress = min(max(step / self.total_timesteps, 0.0), 1.0)
        if self.kind is ScheduleKind.DECREASING:
            progress = math.sqrt(progress)
        return min(self.budget, initial + math.floor((self.budget - initial) * progress))


@dataclass(frozen=True)
class LearnerConfig:
    """One learner run: the agent, the feedback it asks for, and how its reward is learned."""

    env_id: str = field(default="Walker2d-v5", metadata=option(flag="--env"))
    """Environment id, e.g. HalfCheetah-v5."""
    algorithm: str = "ppo"
    """ppo or sac, with the environment's expert recipe as its settings."""
    total_timesteps: int = field(default=100_000, metadata=option(flag="--timesteps"))
    """Environment steps of the run, exactly (PPO's last rollout is cut to the steps left); all environments step
    together, so a count that is not a multiple of --n-envs ends at the next multiple."""
    seed: int = 0
    """Seed of the agent, the environments and the query choices."""
    run_dir: Path = Path("runs/learner")
    """Logs, checkpoints, the feedback database, the effective config.toml."""
    reward: RewardSource = RewardSource.LEARNED
    """learned: from feedback; true: the environment's own reward (the baseline, nothing asked)."""
    feedback_types: tuple[FeedbackType, ...] = field(
        default=tuple(FeedbackType),
        metadata=option(flag="--types", parse=parse_feedback_types, show=feedback_type_names),
    )
    """Comma-separated feedback types to ask for, or all."""
    budget: int = 1000
    """Feedback items over the run."""
    initial_fraction: float = 0.1
    """Share of the budget asked at the start, before the first policy update."""
    schedule: ScheduleKind = ScheduleKind.DECREASING
    """How the rest of the budget is spread over the run: decreasing asks more while the agent changes fastest and
    no type's model ranks its behaviour yet (bench/results/learning/diagnosis.md, H6-H7)."""
    items_per_query: int = 8
    """Items (segments, pairs or start states) per query."""
    type_choice: TypeChoice = TypeChoice.UNCERTAINTY
    """Which type each query asks for."""
    type_mix: dict[FeedbackType, float] = field(
        default_factory=dict, metadata=option(parse=parse_weights, show=_show_weights)
    )
    """Weights for type_choice mix, e.g. rating=2,comparison=1 (none: uniform)."""
    type_costs: dict[FeedbackType, float] = field(
        default_factory=dict, metadata=option(parse=parse_weights, show=_show_weights)
    )
    """Cost of one item per type for type_choice uncertainty, e.g. demonstration=3 (none: 1 each)."""
    type_floor: float = 0.0
    """Under type_choice uncertainty, the least share of the asked items each trained type gets, e.g. 0.05
    (0: none): a type the scores starve keeps enough feedback for its gate to measure it (diagnosis.md H9)."""
    type_yield: bool = False
    """Under type_choice uncertainty, score each type per asked item: times the training items one answered item
    of it gave so far (a description labels each cluster its segment covers, ~25). Off: worse on two seeds
    (diagnosis.md H9b)."""
    type_progress: bool = field(default=True, metadata=option(negate="--no-type-progress"))
    """Under type_choice uncertainty, weigh each type also by how far its uncertainty fell while it was asked: the
    share of the 1/sqrt(items) fall it achieved since it had a quarter of its items, on the segments it was measured
    on then (at least 0.1; kept in the run's progress_references/). A type whose answers do not lower its uncertainty
    stops taking the budget, as corrections took it on Walker2d-v5 (diagnosis.md H9h, H9i). The default since H9i;
    off (--no-type-progress): the chooser of before."""
    type_phases: tuple[TypePhase, ...] = field(
        default=(), metadata=option(parse=parse_type_phases, show=_show_type_phases)
    )
    """Which types may be asked from which fraction of the run on, e.g. 0.2:description (descriptions only once a
    fifth of the steps are taken; before the first phase, all of --types): a schedule of type shares, the bound of
    what moving the budget between types can give (diagnosis.md H9d). None by default."""
    segment_choice: SegmentChoice = SegmentChoice.DISAGREEMENT
    """Which recorded segments a query asks about."""
    combination: Combination = Combination.INVERSE_VARIANCE
    """How the joint reward combines the per-type models."""
    gate_by_validation: bool = field(default=True, metadata=option(negate="--no-gating"))
    """Weigh each type also by how well it explains the feedback it did not train on."""
    gate_power: float = 4.0
    """The validation gates are raised to this power in the joint reward (not in the type choice): higher gives
    the best-validated types most of the say (1: in proportion; on HalfCheetah-v5 the weak types then drowned the
    best one for the first 150k steps, diagnosis.md H7)."""
    gate_on_own_items: bool = field(default=True, metadata=option(negate="--gate-on-others-only"))
    """Count a type's own held-out items in its gate (off: it is judged by the other types' feedback only)."""
    gate_types: tuple[FeedbackType, ...] = field(
        default=AGENT_SEGMENT_TYPES, metadata=option(parse=parse_feedback_types, show=feedback_type_names)
    )
    """The types whose items the gates are measured on, or all: by default the four whose items are about the
    agent's own segments. Demonstrations and corrections set an expert's behaviour against the agent's, and pass
    their own items while ranking the agent backwards early on (diagnosis.md H9e-H9g). A run that asks none of the
    four measures the gates on every type's items."""
    reward_shift: float = REWARD_SHIFT
    """Added to the standardised joint reward (0: off); keeps being alive worth something."""
    learn_shift: bool = False
    """Learn the shift from the answers instead: the level at which segments cut short by a fall lose what the
    answers say their missing steps were worth (``reward/level.py``); ``--reward-shift`` is paid until the answers
    identify it (and where no episode ends by termination, ``shift_after_termination``)."""
    shift_after_termination: bool = field(default=True, metadata=option(negate="--no-shift-after-termination"))
    """With ``--learn-shift``: fit the level only once an episode of the agent's has been seen to end by termination
    (a fall), and pay ``--reward-shift`` until then. Where episodes only end at the time limit the level prices
    nothing, and the fixed shift is what the default pays (diagnosis.md H9l)."""
    reward_clip: bool = field(default=False, metadata=option(negate="--no-reward-clip"))
    """Clip the shifted joint reward at 0, so that no step pays less than ending the episode. Off by default: every
    step scored below -shift std then pays the same 0, with nothing to climb out by, and on HalfCheetah-v5 the agent
    stuck there (diagnosis.md H9g)."""
    segment_length: int = 50
    """Steps of the recorded segments queries ask about."""
    n_envs: int = 4
    """Environments stepped side by side."""
    max_in_flight: int = 8
    """Queries sent but not yet answered, at most (a person should not face a flood)."""
    query_timeout_s: float = field(default=60.0, metadata=option(flag="--query-timeout"))
    """Seconds to wait for one answer before retrying (raise it for people)."""
    query_deadline_s: float = field(default=QUERY_DEADLINE_S, metadata=option(flag="--query-deadline"))
    """Seconds a query is re-sent under its id while unanswered (no answerer, timeouts, overload), from when
    it was first asked, also across a resume; then it fails and its budget is given back (inf: never)."""
    share_feedback: bool = False
    """Also learn from other learners' answered queries on feedback/*."""
    connect: tuple[str, ...] = field(default=(), metadata=option(repeat=True))
    """Zenoh endpoint of the answerers, e.g. tcp/127.0.0.1:7447 (repeatable)."""
    listen: tuple[str, ...] = field(default=(), metadata=option(repeat=True))
    """Zenoh endpoint to listen on (repeatable)."""
    mode: str | None = None
    """Zenoh mode: peer, or client of a router (default: the --zenoh-config file's, else peer)."""
    zenoh_config: Path | None = None
    """Zenoh's own JSON5 configuration (TLS, user/password, access control), under --connect and --listen
    (default: $ZENOH_CONFIG, else none)."""
    answerers: tuple[str, ...] = ()
    """The answerers whose replies are believed, comma-separated: answerer ids, or zid:<Zenoh id> (default: any).
    Replies, statuses and shared feedback from any other are refused and logged."""
    namespace: str = "rlhf"
    """Key prefix of the deployment (the answerers' --namespace)."""
    reward_hidden: tuple[int, ...] = (128, 128, 128)
    """Hidden layer widths of each type's reward MLP, comma-separated."""
    reward_round_s: float = field(default=10.0, metadata=option(flag="--reward-round-seconds"))
    """Seconds between reward-model training rounds (at most)."""
    log_interval: int = LOG_INTERVAL
    """Environment steps between rows of logs/progress.csv and TensorBoard (SB3's own log_interval counts PPO
    updates, or SAC episodes: this counts steps, the plots' x-axis, for both)."""
    checkpoint_every: int = 50_000
    """Steps between checkpoints a crashed or stopped run resumes from."""
    progress_bar: bool = field(default=True, metadata=option(negate="--no-progress"))
    """Show a progress bar."""
    accept_changed_settings: bool = False
    """Resume a run directory even with settings that differ from its config.json in what the run learns (by
    default such a resume is refused: a changed default would otherwise switch a half-trained run silently). The
    changes are appended to the run's resumes.jsonl."""

    def __post_init__(self) -> None:
        if self.log_interval < 1:
            raise ValueError(f"--log-interval is in environment steps, at least 1, got {self.log_interval}")
        if self.gate_power < 0:
            raise ValueError(f"--gate-power must be >= 0, got {self.gate_power}")

    def schedule_for(self) -> FeedbackSchedule:
        return FeedbackSchedule(self.budget, self.total_timesteps, self.initial_fraction, self.schedule)
