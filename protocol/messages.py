"""Typed, frozen messages of the feedback protocol (schema version ``SCHEMA_VERSION``).

Every query carries a ``query_id`` (chosen by the asker, unique per asker) and the ``env_id`` it is
about; every reply carries the ``query_id`` it answers and the ``answerer`` that produced it. The
codec adds the schema version to every message on the wire. Items of a reply are in the order of
the query's items; an item is ``None`` where the answerer skipped it ("can't tell").

Constructors validate shapes, dtypes and ranges and raise ``ValidationError`` saying what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from protocol.arrays import check_array
from protocol.errors import ErrorCode, ValidationError
from protocol.limits import MAX_ITEMS, MAX_SEGMENT_STEPS, MAX_STATUS_DETAILS, MAX_STRING_LENGTH

SCHEMA_VERSION = 4
"""Version of the message schema (docs/protocol.md § 9): the newest this side reads and writes."""
SCHEMA_VERSIONS = (3, 4)
"""The versions this side reads; answerers reply ``schema_version_mismatch`` to any other. A
message is written in the lowest version that carries it (``schema_version_of``), so a peer of
version 3 still reads every message but those naming what version 4 added."""

_ID_PATTERN = re.compile(r"[A-Za-z0-9_.:\-]+")


class FeedbackType(StrEnum):
    """The six feedback types of the paper; the values name keys and wire kinds."""

    RATING = "rating"
    COMPARISON = "comparison"
    DEMONSTRATION = "demonstration"
    CORRECTION = "correction"
    DESCRIPTION = "description"
    DESCRIPTIVE_PREFERENCE = "descriptive_preference"


class Preference(StrEnum):
    """Answer to a pairwise question: which of the two is better, or neither clearly."""

    FIRST = "first"
    SECOND = "second"
    EQUAL = "equal"


class Backend(StrEnum):
    """How a ``SimState`` restores a simulator; each names the fields it needs."""

    MUJOCO = "mujoco"
    """``physics`` = ``mj_getState(..., mjSTATE_INTEGRATION)`` (float64), ``elapsed_steps``."""
    METAWORLD = "metaworld"
    """As mujoco (INTEGRATION includes mocap), plus ``prev_obs`` and ``path_length``."""
    HIGHWAY = "highway"
    """``reset_seed`` and ``action_history`` (int64, the discrete actions since reset)."""


_REQUIRED_STATE_FIELDS: dict[Backend, tuple[str, ...]] = {
    Backend.MUJOCO: ("physics",),
    Backend.METAWORLD: ("physics", "prev_obs", "path_length", "task"),
    Backend.HIGHWAY: ("reset_seed", "action_history"),
}


def check_id(name: str, value: object) -> str:
    """Validate an identifier (query id, env id, answerer id): 1-256 chars of ``[A-Za-z0-9_.:-]``."""
    if not isinstance(value, str) or not 0 < len(value) <= MAX_STRING_LENGTH or not _ID_PATTERN.fullmatch(value):
        raise ValidationError(
            f"{name}: must be 1-{MAX_STRING_LENGTH} characters of letters, digits and _ . : -; got {value!r}"
        )
    return value


def _check_items(name: str, items: object, item_type: type | tuple[type, ...]) -> None:
    if not isinstance(items, tuple):
        raise ValidationError(f"{name}: expected a tuple, got {type(items).__name__}")
    if not 0 < len(items) <= MAX_ITEMS:
        raise ValidationError(f"{name}: a query carries 1-{MAX_ITEMS} items, got {len(items)}")
    for i, item in enumerate(items):
        if not isinstance(item, item_type):
            raise ValidationError(f"{name}[{i}]: expected {item_type}, got {type(item).__name__}")


def _check_reply_items(name: str, items: object, item_type: type | tuple[type, ...]) -> None:
    if not isinstance(items, tuple) or len(items) > MAX_ITEMS:
        raise ValidationError(f"{name}: expected a tuple of at most {MAX_ITEMS} items")
    for i, item in enumerate(items):
        if item is not None and not isinstance(item, item_type):
            raise ValidationError(f"{name}[{i}]: expected {item_type} or None, got {type(item).__name__}")


@dataclass(frozen=True)
class SimState:
    """A simulator snapshot from which an answerer restores the exact state of an episode.

    Attributes:
        backend: which restore procedure applies (see ``Backend``).
        elapsed_steps: steps since reset (the TimeLimit counter), >= 0.
        physics: ``(n,)`` float64, MuJoCo ``mjSTATE_INTEGRATION`` state (mujoco, metaworld).
        prev_obs: the previous-frame part of the observation at the snapshot (Meta-World stacks
            the last frame into each observation: ``obs[18:36]`` in v3), float64 (metaworld).
        path_length: Meta-World's ``curr_path_length`` (metaworld).
        task: Meta-World's task vector ``_last_rand_vec`` (the episode's object and goal
            positions), float64 (metaworld).
        reset_seed: the seed passed to ``reset`` (highway).
        action_history: ``(elapsed_steps,)`` int64, actions taken since that reset (highway).
    """

    backend: Backend
    elapsed_steps: int
    physics: np.ndarray | None = None
    prev_obs: np.ndarray | None = None
    path_length: int | None = None
    reset_seed: int | None = None
    action_history: np.ndarray | None = None
    task: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.backend, Backend):
            raise ValidationError(f"start.backend: expected one of {[b.value for b in Backend]}, got {self.backend!r}")
        object.__setattr__(self, "elapsed_steps", _check_int("start.elapsed_steps", self.elapsed_steps, minimum=0))
        if self.physics is not None:
            object.__setattr__(self, "physics", check_array("start.physics", self.physics, ndim=1, kind="f"))
        if self.prev_obs is not None:
            object.__setattr__(self, "prev_obs", check_array("start.prev_obs", self.prev_obs, ndim=1, kind="f"))
        if self.task is not None:
            object.__setattr__(self, "task", check_array("start.task", self.task, ndim=1, kind="f"))
        if self.path_length is not None:
            object.__setattr__(self, "path_length", _check_int("start.path_length", self.path_length, minimum=0))
        if self.reset_seed is not None:
            object.__setattr__(self, "reset_seed", _check_int("start.reset_seed", self.reset_seed, minimum=0))
        if self.action_history is not None:
            history = check_array("start.action_history", self.action_history, ndim=1, kind="i")
            object.__setattr__(self, "action_history", history)
        for name in _REQUIRED_STATE_FIELDS[self.backend]:
            if getattr(self, name) is None:
                raise ValidationError(f"start.{name}: required for backend {self.backend.value!r}")


def _check_int(name: str, value: object, *, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValidationError(f"{name}: expected an integer, got {type(value).__name__}")
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        if minimum is not None and maximum is not None:
            raise ValidationError(f"{name}: {value} outside [{minimum}, {maximum}]")
        bound = f"at least {minimum}" if minimum is not None else f"at most {maximum}"
        raise ValidationError(f"{name}: {value} must be {bound}")
    return int(value)


def _check_float(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValidationError(f"{name}: expected a number, got {type(value).__name__}")
    if not np.isfinite(value):
        raise ValidationError(f"{name}: must be finite, got {value}")
    return float(value)


@dataclass(frozen=True)
class Segment:
    """A piece of an episode: what the agent saw and did, and where it started.

    Attributes:
        observations: ``(T, *obs_shape)`` float, raw (unnormalised) env observations;
            ``observations[t]`` is the observation on which ``actions[t]`` was taken, so
            ``observations[0]`` is the observation of ``start``.
        actions: ``(T, act_dim)`` float for continuous actions, exactly as passed to ``env.step``;
            ``(T,)`` int for discrete actions.
        start: the snapshot of the simulator at ``observations[0]``.
    """

    observations: np.ndarray
    actions: np.ndarray
    start: SimState

    def __post_init__(self) -> None:
        obs = check_array("segment.observations", self.observations, kind="f")
        actions = check_array("segment.actions", self.actions, kind="fi")
        if obs.ndim < 2:
            raise ValidationError(f"segment.observations: expected (T, *obs_shape), got shape {obs.shape}")
        if actions.dtype.kind == "f" and actions.ndim != 2:
            raise ValidationError(f"segment.actions: continuous actions must be (T, act_dim), got {actions.shape}")
        if actions.dtype.kind == "i" and actions.ndim != 1:
            raise ValidationError(f"segment.actions: discrete actions must be (T,), got {actions.shape}")
        if not 0 < len(obs) <= MAX_SEGMENT_STEPS:
            raise ValidationError(f"segment: length {len(obs)} outside 1-{MAX_SEGMENT_STEPS} steps")
        if len(actions) != len(obs):
            raise ValidationError(
                f"segment: {len(obs)} observations but {len(actions)} actions (one action per observation)"
            )
        if not isinstance(self.start, SimState):
            raise ValidationError(f"segment.start: expected SimState, got {type(self.start).__name__}")
        object.__setattr__(self, "observations", obs)
        object.__setattr__(self, "actions", actions)

    def __len__(self) -> int:
        return len(self.observations)


@dataclass(frozen=True)
class _Query:
    query_id: str
    env_id: str

    def __post_init__(self) -> None:
        check_id("query_id", self.query_id)
        check_id("env_id", self.env_id)


@dataclass(frozen=True)
class RatingQuery(_Query):
    """Rate each segment on the scale 1 (worst) to 10 (best)."""

    segments: tuple[Segment, ...]
    feedback_type = FeedbackType.RATING

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_items("segments", self.segments, Segment)


@dataclass(frozen=True)
class ComparisonQuery(_Query):
    """For each pair of segments, say which is better, or that they are about equal."""

    pairs: tuple[tuple[Segment, Segment], ...]
    feedback_type = FeedbackType.COMPARISON

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_pairs("pairs", self.pairs)


@dataclass(frozen=True)
class DemonstrationQuery(_Query):
    """Show good behaviour for ``horizon`` steps from each start state."""

    starts: tuple[SimState, ...]
    horizon: int
    feedback_type = FeedbackType.DEMONSTRATION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_items("starts", self.starts, SimState)
        object.__setattr__(self, "horizon", _check_int("horizon", self.horizon, minimum=1, maximum=MAX_SEGMENT_STEPS))


@dataclass(frozen=True)
class CorrectionQuery(_Query):
    """For each segment, show better behaviour from its start state, of the same length."""

    segments: tuple[Segment, ...]
    feedback_type = FeedbackType.CORRECTION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_items("segments", self.segments, Segment)


@dataclass(frozen=True)
class DescriptionQuery(_Query):
    """Describe the regions of state-action space that each segment's (s, a) pairs fall in."""

    segments: tuple[Segment, ...]
    feedback_type = FeedbackType.DESCRIPTION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_items("segments", self.segments, Segment)


@dataclass(frozen=True)
class DescriptivePreferenceQuery(_Query):
    """For each pair of regions (each named by a segment's (s, a) pairs), say which is better."""

    pairs: tuple[tuple[Segment, Segment], ...]
    feedback_type = FeedbackType.DESCRIPTIVE_PREFERENCE

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_pairs("pairs", self.pairs)


def _check_pairs(name: str, pairs: object) -> None:
    _check_items(name, pairs, tuple)
    assert isinstance(pairs, tuple)
    for i, pair in enumerate(pairs):
        if len(pair) != 2 or not all(isinstance(s, Segment) for s in pair):
            raise ValidationError(f"{name}[{i}]: expected a pair of two segments")


Query = (
    RatingQuery | ComparisonQuery | DemonstrationQuery | CorrectionQuery | DescriptionQuery | DescriptivePreferenceQuery
)


@dataclass(frozen=True)
class ClusterDescription:
    """One cluster of (state, action) pairs as the answerer sees it (one row of a ``Description``).

    Attributes:
        cluster_id: index of the cluster in the answerer's current clustering (ids are only
            meaningful within one reply: a re-fit renumbers clusters).
        mean_observation: ``obs_shape`` float64, the mean raw observation of its members.
        mean_action: ``(act_dim,)`` float64 (continuous) or ``()`` float64 (discrete: mean index).
        reward: the judged per-step reward of the cluster (mean member reward, plus noise).
        size: number of members when it was described.
    """

    cluster_id: int
    mean_observation: np.ndarray
    mean_action: np.ndarray
    reward: float
    size: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "cluster_id", _check_int("cluster.cluster_id", self.cluster_id, minimum=0))
        object.__setattr__(self, "mean_observation", check_array("cluster.mean_observation", self.mean_observation))
        object.__setattr__(self, "mean_action", check_array("cluster.mean_action", self.mean_action))
        object.__setattr__(self, "reward", _check_float("cluster.reward", self.reward))
        object.__setattr__(self, "size", _check_int("cluster.size", self.size, minimum=0))


@dataclass(frozen=True)
class Description:
    """The description of one segment's (s, a) pairs, column by column (one row per cluster).

    Columnar on purpose: a segment touches tens of clusters, and one array per field keeps
    encoding and decoding a few arrays long instead of two arrays per cluster.

    Attributes:
        assignments: ``(T,)`` int64, for each pair the id of the cluster it falls in.
        cluster_ids: ``(k,)`` int64, the distinct ids in ``assignments``, ascending.
        mean_observations: ``(k, *obs_shape)`` float64, mean raw observation of each cluster's members.
        mean_actions: ``(k, act_dim)`` float64 (continuous) or ``(k,)`` float64 (discrete: mean index).
        rewards: ``(k,)`` float64, the judged per-step reward of each cluster.
        sizes: ``(k,)`` int64, members of each cluster when it was described.
    """

    assignments: np.ndarray
    cluster_ids: np.ndarray
    mean_observations: np.ndarray
    mean_actions: np.ndarray
    rewards: np.ndarray
    sizes: np.ndarray

    def __post_init__(self) -> None:
        assignments = check_array("description.assignments", self.assignments, ndim=1, kind="i")
        ids = check_array("description.cluster_ids", self.cluster_ids, ndim=1, kind="i")
        observations = check_array("description.mean_observations", self.mean_observations, kind="f")
        actions = check_array("description.mean_actions", self.mean_actions, kind="f")
        rewards = check_array("description.rewards", self.rewards, ndim=1, kind="f")
        sizes = check_array("description.sizes", self.sizes, ndim=1, kind="i")
        k = len(ids)
        for name, column in (
            ("mean_observations", observations),
            ("mean_actions", actions),
            ("rewards", rewards),
            ("sizes", sizes),
        ):
            if column.ndim == 0 or len(column) != k:
                raise ValidationError(f"description.{name}: expected {k} rows (one per cluster id), got {column.shape}")
        if k and (ids[0] < 0 or (ids[1:] <= ids[:-1]).any()):
            raise ValidationError("description.cluster_ids: must be non-negative, distinct and ascending")
        if k and sizes.min() < 0:
            raise ValidationError("description.sizes: must be non-negative")
        # ids are ascending, so a binary search finds each assignment's row (cheaper than setdiff1d);
        # a row past the end means an id above them all.
        rows = ids.searchsorted(assignments)
        if len(assignments) and (k == 0 or rows.max() >= k or (ids[rows] != assignments).any()):
            missing = np.setdiff1d(assignments, ids)
            raise ValidationError(f"description: assignments name clusters {missing.tolist()} that are not described")
        for name, value in (
            ("assignments", assignments),
            ("cluster_ids", ids),
            ("mean_observations", observations),
            ("mean_actions", actions),
            ("rewards", rewards),
            ("sizes", sizes),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def from_clusters(cls, assignments: np.ndarray, clusters: tuple[ClusterDescription, ...]) -> Description:
        """Build it from one ``ClusterDescription`` per cluster (in ascending id order)."""
        if not isinstance(clusters, tuple) or not all(isinstance(c, ClusterDescription) for c in clusters):
            raise ValidationError("description.clusters: expected a tuple of ClusterDescription")
        if not clusters:
            raise ValidationError("description.clusters: at least one cluster is needed to know the shapes")
        return cls(
            assignments=assignments,
            cluster_ids=np.array([c.cluster_id for c in clusters], dtype=np.int64),
            mean_observations=np.stack([np.asarray(c.mean_observation, np.float64) for c in clusters]),
            mean_actions=np.stack([np.asarray(c.mean_action, np.float64) for c in clusters]),
            rewards=np.array([c.reward for c in clusters], dtype=np.float64),
            sizes=np.array([c.size for c in clusters], dtype=np.int64),
        )

    @property
    def clusters(self) -> tuple[ClusterDescription, ...]:
        """One ``ClusterDescription`` per row (a convenience view; the columns are the data)."""
        return tuple(
            ClusterDescription(
                int(i),
                np.asarray(self.mean_observations[r]),
                np.asarray(self.mean_actions[r]),  # a 0-d array for discrete actions
                float(self.rewards[r]),
                int(self.sizes[r]),
            )
            for r, i in enumerate(self.cluster_ids)
        )

    @property
    def reward(self) -> float:
        """The region's judged reward: the mean over its pairs of their cluster's reward."""
        rows = np.searchsorted(self.cluster_ids, self.assignments)
        return float(self.rewards[rows].mean())

    def judged_reward(self, cluster_id: int | None = None) -> float:
        """The judged per-step reward of cluster ``cluster_id``, or of the whole region (None).

        Raises:
            KeyError: the cluster is not described here.
        """
        return self.reward if cluster_id is None else float(self.rewards[self.row(cluster_id)])

    def row(self, cluster_id: int) -> int:
        """The row of cluster ``cluster_id`` in the columns.

        Raises:
            KeyError: the cluster is not described here.
        """
        row = int(np.searchsorted(self.cluster_ids, cluster_id))
        if row == len(self.cluster_ids) or self.cluster_ids[row] != cluster_id:
            raise KeyError(cluster_id)
        return row


@dataclass(frozen=True)
class Correction:
    """A correction: better behaviour from the segment's start state, or ``segment=None`` when the
    answerer found no behaviour better than the original ("no better behaviour found")."""

    segment: Segment | None

    def __post_init__(self) -> None:
        if self.segment is not None and not isinstance(self.segment, Segment):
            raise ValidationError(f"correction.segment: expected a Segment or None, got {type(self.segment).__name__}")

    @property
    def found(self) -> bool:
        return self.segment is not None


@dataclass(frozen=True)
class DescriptivePreference:
    """Which of two regions is better, or of one cluster of each (the paper's sampled clusters),
    with the descriptions the judgement rests on.

    Attributes:
        preference: which side is better, or neither clearly.
        first: the description of the pair's first segment.
        second: the description of the pair's second segment.
        first_cluster: the cluster of ``first`` that was judged, one of its ``cluster_ids``; None
            when the whole regions were (schema version 4).
        second_cluster: the cluster of ``second`` that was judged; named exactly when
            ``first_cluster`` is.
    """

    preference: Preference
    first: Description
    second: Description
    first_cluster: int | None = None
    second_cluster: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.preference, Preference):
            raise ValidationError(
                f"preference: expected one of {[p.value for p in Preference]}, got {self.preference!r}"
            )
        if not isinstance(self.first, Description) or not isinstance(self.second, Description):
            raise ValidationError("preference: first and second must be Descriptions")
        if (self.first_cluster is None) != (self.second_cluster is None):
            raise ValidationError(
                "preference: first_cluster and second_cluster name the judged cluster of each side: both or neither"
            )
        for name, cluster, description in (
            ("first_cluster", self.first_cluster, self.first),
            ("second_cluster", self.second_cluster, self.second),
        ):
            if cluster is None:
                continue
            cluster_id = _check_int(f"preference.{name}", cluster, minimum=0)
            try:
                description.row(cluster_id)
            except KeyError:
                side = name.split("_")[0]
                raise ValidationError(
                    f"preference.{name}: cluster {cluster_id} is not among the {side} description's cluster_ids"
                ) from None
            object.__setattr__(self, name, cluster_id)

    @property
    def sampled(self) -> bool:
        """Whether one named cluster of each side was judged, not the whole regions."""
        return self.first_cluster is not None

    @property
    def rewards(self) -> tuple[float, float]:
        """The two judged per-step rewards the preference compares: the named clusters', or the
        regions' (the mean over each segment's pairs of their cluster's reward)."""
        return self.first.judged_reward(self.first_cluster), self.second.judged_reward(self.second_cluster)


@dataclass(frozen=True)
class _Reply:
    query_id: str
    answerer: str

    def __post_init__(self) -> None:
        check_id("query_id", self.query_id)
        check_id("answerer", self.answerer)


@dataclass(frozen=True)
class RatingReply(_Reply):
    """One integer rating 1-10 (10 = best) per segment, or None where skipped."""

    ratings: tuple[int | None, ...]
    feedback_type = FeedbackType.RATING

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("ratings", self.ratings, (int, np.integer))
        ratings = tuple(
            None if r is None else _check_int(f"ratings[{i}]", r, minimum=1, maximum=10)
            for i, r in enumerate(self.ratings)
        )
        object.__setattr__(self, "ratings", ratings)


@dataclass(frozen=True)
class ComparisonReply(_Reply):
    preferences: tuple[Preference | None, ...]
    feedback_type = FeedbackType.COMPARISON

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("preferences", self.preferences, Preference)


@dataclass(frozen=True)
class DemonstrationReply(_Reply):
    """One demonstration per start state: a segment of ``horizon`` steps (shorter if the episode
    ends) starting there, or None where skipped."""

    demonstrations: tuple[Segment | None, ...]
    feedback_type = FeedbackType.DEMONSTRATION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("demonstrations", self.demonstrations, Segment)


@dataclass(frozen=True)
class CorrectionReply(_Reply):
    corrections: tuple[Correction | None, ...]
    feedback_type = FeedbackType.CORRECTION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("corrections", self.corrections, Correction)


@dataclass(frozen=True)
class DescriptionReply(_Reply):
    descriptions: tuple[Description | None, ...]
    feedback_type = FeedbackType.DESCRIPTION

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("descriptions", self.descriptions, Description)


@dataclass(frozen=True)
class DescriptivePreferenceReply(_Reply):
    preferences: tuple[DescriptivePreference | None, ...]
    feedback_type = FeedbackType.DESCRIPTIVE_PREFERENCE

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_reply_items("preferences", self.preferences, DescriptivePreference)


Reply = (
    RatingReply | ComparisonReply | DemonstrationReply | CorrectionReply | DescriptionReply | DescriptivePreferenceReply
)


@dataclass(frozen=True)
class ErrorReply:
    """The answer to a query that got no label. ``query_id`` is ``"unknown"`` when the query's id
    could not be read."""

    query_id: str
    answerer: str
    code: ErrorCode
    message: str

    def __post_init__(self) -> None:
        check_id("answerer", self.answerer)
        if self.query_id != "unknown":
            check_id("query_id", self.query_id)
        if not isinstance(self.code, ErrorCode):
            raise ValidationError(f"code: expected an ErrorCode, got {self.code!r}")
        if not isinstance(self.message, str):
            raise ValidationError("message: expected a string")


@dataclass(frozen=True)
class FeedbackRecord:
    """What is published on ``feedback/<type>`` for every answered query.

    Attributes:
        env_id: the environment of the query.
        query: the query as it was asked.
        reply: the reply that was sent.
        answered_at: Unix time (s) the reply was sent.
        latency_s: seconds from receiving the query to replying.
    """

    env_id: str
    query: Query
    reply: Reply
    answered_at: float
    latency_s: float

    def __post_init__(self) -> None:
        check_id("env_id", self.env_id)
        object.__setattr__(self, "answered_at", _check_float("answered_at", self.answered_at))
        object.__setattr__(self, "latency_s", _check_float("latency_s", self.latency_s))
        if self.query.query_id != self.reply.query_id:
            raise ValidationError(f"record: reply answers {self.reply.query_id!r}, query is {self.query.query_id!r}")


@dataclass(frozen=True)
class AnswererStatus:
    """What an answerer's status key returns.

    Attributes:
        answerer: its id (also the last chunk of its keys).
        env_id: the environment it answers for.
        feedback_types: the types it serves.
        started_at: Unix time (s) it started.
        details: free-form map of numbers and strings (calibration size, clusters, experts,
            counts, latencies...), documented by each answerer.
    """

    answerer: str
    env_id: str
    feedback_types: tuple[FeedbackType, ...]
    started_at: float
    details: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_id("answerer", self.answerer)
        check_id("env_id", self.env_id)
        object.__setattr__(self, "started_at", _check_float("started_at", self.started_at))
        if not all(isinstance(t, FeedbackType) for t in self.feedback_types):
            raise ValidationError("status.feedback_types: expected FeedbackType values")
        if not isinstance(self.details, dict) or len(self.details) > MAX_STATUS_DETAILS:
            raise ValidationError(f"status.details: expected a map of at most {MAX_STATUS_DETAILS} entries")
        _check_details("status.details", self.details, depth=0)


_DETAIL_SCALARS = (type(None), bool, int, float, str, np.bool_, np.integer, np.floating)
_MAX_DETAIL_DEPTH = 8


def _check_details(name: str, value: object, *, depth: int) -> None:
    """Status details hold what msgpack carries plainly: nil, bools, numbers, strings, and lists
    and str-keyed maps of them (numpy scalars are written as their Python values)."""
    if isinstance(value, _DETAIL_SCALARS):
        return
    if depth >= _MAX_DETAIL_DEPTH:
        raise ValidationError(f"{name}: nested deeper than {_MAX_DETAIL_DEPTH} levels")
    if isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _check_details(f"{name}[{i}]", item, depth=depth + 1)
    elif isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValidationError(f"{name}: keys must be strings, got {type(key).__name__}")
            _check_details(f"{name}.{key}", item, depth=depth + 1)
    else:
        raise ValidationError(
            f"{name}: {type(value).__name__} cannot travel; use nil, bool, numbers, strings, lists or maps"
        )


Message = Query | Reply | ErrorReply | FeedbackRecord | AnswererStatus


_ADDED_IN = {4: "first_cluster and second_cluster (the judged clusters of a descriptive preference)"}
"""What each version added that an older one cannot carry."""


def schema_version_of(message: Message) -> int:
    """The lowest schema version that carries ``message``: 4 where a descriptive preference names
    its judged clusters, 3 otherwise (a record: that of its query and reply)."""
    if isinstance(message, FeedbackRecord):
        return max(schema_version_of(message.query), schema_version_of(message.reply))
    if isinstance(message, DescriptivePreferenceReply) and any(
        p is not None and p.sampled for p in message.preferences
    ):
        return 4
    return SCHEMA_VERSIONS[0]


def check_schema_version(schema: int, message: Message) -> None:
    """Raise ``ValidationError`` if a message read as version ``schema`` holds what only a later one has
    (to version 3, the fields 4 added are unknown fields)."""
    needed = schema_version_of(message)
    if schema < needed:
        raise ValidationError(
            f"schema: version {schema} has no {_ADDED_IN[needed]}; send this message as version {needed}"
        )
