"""Message construction: what the constructors accept, what they refuse, and the helpers they carry."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import protocol as p
from protocol.arrays import check_array
from protocol.limits import MAX_ITEMS, MAX_SEGMENT_STEPS
from tests.support.messages import Make


def _refused(fragment: str) -> Any:
    return pytest.raises(p.ValidationError, match=fragment)


def _state() -> p.SimState:
    return Make.mujoco_state()


# --- segments ----------------------------------------------------------------------------------


def test_segment_of_continuous_and_discrete_actions() -> None:
    continuous = p.Segment(np.zeros((3, 5, 5), np.float32), np.zeros((3, 2), np.float64), _state())
    discrete = p.Segment(np.zeros((3, 4)), np.array([0, 1, 2]), Make.highway_state())
    assert len(continuous) == 3 and continuous.observations.shape == (3, 5, 5)
    assert discrete.actions.dtype == np.int64 and discrete.actions.shape == (3,)


@pytest.mark.parametrize(
    ("observations", "actions", "fragment"),
    [
        (np.zeros((3, 4)), np.zeros((2, 2)), r"segment: 3 observations but 2 actions \(one action per observation\)"),
        (np.zeros((3, 4)), np.zeros(3), r"segment.actions: continuous actions must be \(T, act_dim\)"),
        (np.zeros((3, 4)), np.zeros((3, 1), np.int64), r"segment.actions: discrete actions must be \(T,\)"),
        (np.zeros(3), np.zeros((3, 1)), r"segment.observations: expected \(T, \*obs_shape\)"),
        (np.zeros((3, 4), np.int64), np.zeros((3, 1)), "segment.observations: dtype int64 not allowed"),
        (np.zeros((3, 4), np.float16), np.zeros((3, 1)), "segment.observations: dtype float16 cannot travel"),
        (np.zeros((3, 4)), np.zeros((3, 1), np.uint8), "segment.actions: dtype uint8 not allowed"),
        (np.zeros((3, 4)), np.zeros((3,), np.int16), "segment.actions: dtype int16 cannot travel"),
        (np.zeros((3, 4)), np.zeros((3, 1), np.complex64), "segment.actions: dtype complex64 not allowed"),
        (np.zeros((0, 4)), np.zeros((0, 1)), "segment: length 0 outside 1-1000"),
        (np.zeros((MAX_SEGMENT_STEPS + 1, 1)), np.zeros((MAX_SEGMENT_STEPS + 1, 1)), "segment: length 1001 outside"),
        (np.zeros((2, 1, 1, 1, 1)), np.zeros((2, 1)), "segment.observations: 5 dimensions exceed the limit of 4"),
        ([[0.0], [1.0]], np.zeros((2, 1)), "segment.observations: expected a numpy array, got list"),
        (np.array([[0.0], [np.nan]]), np.zeros((2, 1)), "segment.observations: contains NaN or infinite values"),
        (np.zeros((2, 1)), np.array([[0.0], [-np.inf]]), "segment.actions: contains NaN or infinite values"),
    ],
)
def test_segment_refuses(observations: Any, actions: Any, fragment: str) -> None:
    with _refused(fragment):
        p.Segment(observations, actions, _state())


def test_segment_needs_a_sim_state() -> None:
    with _refused("segment.start: expected SimState, got dict"):
        p.Segment(np.zeros((2, 1)), np.zeros((2, 1)), {"backend": "mujoco"})  # type: ignore[arg-type]


def test_segment_holds_a_read_only_copy() -> None:
    observations = np.zeros((2, 3))
    segment = p.Segment(observations, np.zeros((2, 1)), _state())
    observations[0, 0] = 5.0
    assert segment.observations[0, 0] == 0.0
    assert not segment.observations.flags.writeable and not segment.actions.flags.writeable


# --- simulator states --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"backend": p.Backend.MUJOCO}, "start.physics: required for backend 'mujoco'"),
        (
            {"backend": p.Backend.METAWORLD, "physics": np.zeros(3), "path_length": 0, "task": np.zeros(6)},
            "start.prev_obs: required for backend 'metaworld'",
        ),
        (
            {"backend": p.Backend.METAWORLD, "physics": np.zeros(3), "prev_obs": np.zeros(18), "task": np.zeros(6)},
            "start.path_length: required for backend 'metaworld'",
        ),
        (
            {"backend": p.Backend.METAWORLD, "physics": np.zeros(3), "prev_obs": np.zeros(18), "path_length": 0},
            "start.task: required for backend 'metaworld'",
        ),
        (
            {
                "backend": p.Backend.METAWORLD,
                "physics": np.zeros(3),
                "prev_obs": np.zeros(18),
                "path_length": 0,
                "task": np.array([0.0, np.inf]),
            },
            "start.task: contains",
        ),
        (
            {"backend": p.Backend.HIGHWAY, "action_history": np.zeros(0, np.int64)},
            "start.reset_seed: required for backend 'highway'",
        ),
        ({"backend": p.Backend.HIGHWAY, "reset_seed": 1}, "start.action_history: required for backend 'highway'"),
        ({"backend": "mujoco", "physics": np.zeros(3)}, "start.backend: expected one of"),
        ({"backend": p.Backend.MUJOCO, "physics": np.zeros((2, 3))}, "start.physics: expected 1 dimensions"),
        ({"backend": p.Backend.MUJOCO, "physics": np.zeros(3, np.int64)}, "start.physics: dtype int64 not allowed"),
        ({"backend": p.Backend.MUJOCO, "physics": np.array([0.0, np.nan])}, "start.physics: contains NaN"),
        (
            {"backend": p.Backend.HIGHWAY, "reset_seed": -1, "action_history": np.zeros(0, np.int64)},
            "start.reset_seed: -1 must be at least 0",
        ),
        (
            {"backend": p.Backend.HIGHWAY, "reset_seed": 1, "action_history": np.zeros(2)},
            "start.action_history: dtype float64 not allowed",
        ),
        (
            {
                "backend": p.Backend.METAWORLD,
                "physics": np.zeros(3),
                "prev_obs": np.zeros(3),
                "path_length": True,
                "task": np.zeros(6),
            },
            "start.path_length: expected an integer, got bool",
        ),
    ],
)
def test_sim_state_refuses(kwargs: dict[str, Any], fragment: str) -> None:
    kwargs.setdefault("elapsed_steps", 0)
    with _refused(fragment):
        p.SimState(**kwargs)


@pytest.mark.parametrize("elapsed", [-1, 1.5, "3", None, True])
def test_sim_state_elapsed_steps_is_a_non_negative_int(elapsed: Any) -> None:
    with _refused("start.elapsed_steps"):
        p.SimState(p.Backend.MUJOCO, elapsed, physics=np.zeros(3))


def test_sim_states_of_every_backend() -> None:
    states = [Make.mujoco_state(), Make.metaworld_state(), Make.highway_state()]
    assert [s.backend.value for s in states] == ["mujoco", "metaworld", "highway"]
    assert states[2].action_history is not None and states[2].action_history.shape == (states[2].elapsed_steps,)


def test_numpy_integers_in_int_fields_can_be_encoded() -> None:
    state = p.SimState(p.Backend.MUJOCO, np.int64(3), physics=np.zeros(3))
    query = p.DemonstrationQuery("q", "e", (state,), horizon=np.int64(5))  # type: ignore[arg-type]
    decoded = p.decode(p.encode(query))
    assert decoded.horizon == 5 and decoded.starts[0].elapsed_steps == 3  # type: ignore[union-attr]


# --- queries -----------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", [p.RatingQuery, p.CorrectionQuery, p.DescriptionQuery])
def test_segment_queries_need_1_to_max_items_in_a_tuple(cls: Any) -> None:
    segment = Make.segment()
    assert len(cls("q", "e", (segment,) * MAX_ITEMS).segments) == MAX_ITEMS
    with _refused("segments: a query carries 1-256 items, got 0"):
        cls("q", "e", ())
    with _refused("segments: a query carries 1-256 items, got 257"):
        cls("q", "e", (segment,) * (MAX_ITEMS + 1))
    with _refused("segments: expected a tuple, got list"):
        cls("q", "e", [segment])
    with _refused(r"segments\[1\]: expected"):
        cls("q", "e", (segment, "not a segment"))


@pytest.mark.parametrize("cls", [p.ComparisonQuery, p.DescriptivePreferenceQuery])
def test_pair_queries_need_pairs_of_segments(cls: Any) -> None:
    a, b = Make.segment(), Make.segment(seed=1)
    assert cls("q", "e", ((a, b),)).pairs[0][1] is b
    with _refused(r"pairs\[0\]: expected a pair of two segments"):
        cls("q", "e", ((a, b, a),))
    with _refused(r"pairs\[0\]: expected a pair of two segments"):
        cls("q", "e", ((a, "b"),))
    with _refused(r"pairs\[0\]: expected"):
        cls("q", "e", ([a, b],))


@pytest.mark.parametrize(
    ("horizon", "ok"), [(1, True), (MAX_SEGMENT_STEPS, True), (0, False), (MAX_SEGMENT_STEPS + 1, False), (2.0, False)]
)
def test_demonstration_horizon(horizon: Any, ok: bool) -> None:
    if ok:
        assert p.DemonstrationQuery("q", "e", (_state(),), horizon).horizon == horizon
    else:
        with _refused("horizon"):
            p.DemonstrationQuery("q", "e", (_state(),), horizon)


@pytest.mark.parametrize("bad_id", ["", "a b", "a/b", "a*", "#", "?", "x" * 257, 7, None])
@pytest.mark.parametrize("field", ["query_id", "env_id"])
def test_query_ids(bad_id: Any, field: str) -> None:
    kwargs = {"query_id": "q", "env_id": "e", field: bad_id}
    with _refused(f"{field}: must be 1-256 characters"):
        p.RatingQuery(segments=(Make.segment(),), **kwargs)


def test_ids_allow_letters_digits_and_punctuation() -> None:
    query = p.RatingQuery("run-3:batch_7.q42", "Hopper-v5", (Make.segment(),))
    assert query.query_id == "run-3:batch_7.q42"


# --- replies -----------------------------------------------------------------------------------


@pytest.mark.parametrize("rating", [0, 11, -3, 5.0, True, "7", np.int64(11)])
def test_rating_range_and_type(rating: Any) -> None:
    with _refused(r"ratings\[1\]"):
        p.RatingReply("q", "a", (4, rating))


def test_ratings_allow_one_to_ten_and_none() -> None:
    assert p.RatingReply("q", "a", (1, 10, None)).ratings == (1, 10, None)


def test_reply_items() -> None:
    assert p.ComparisonReply("q", "a", ()).preferences == ()
    with _refused(r"preferences\[0\]: expected .* or None, got str"):
        p.ComparisonReply("q", "a", ("first",))  # type: ignore[arg-type]
    with _refused("at most 256 items"):
        p.RatingReply("q", "a", (5,) * (MAX_ITEMS + 1))
    with _refused("expected a tuple"):
        p.DemonstrationReply("q", "a", [None])  # type: ignore[arg-type]
    with _refused(r"corrections\[0\]: expected"):
        p.CorrectionReply("q", "a", (Make.segment(),))  # type: ignore[arg-type]


@pytest.mark.parametrize(("field", "bad"), [("query_id", ""), ("answerer", "a/b"), ("answerer", "")])
def test_reply_ids(field: str, bad: str) -> None:
    kwargs = {"query_id": "q", "answerer": "a", field: bad}
    with _refused(field):
        p.RatingReply(ratings=(1,), **kwargs)


def test_correction_found() -> None:
    assert p.Correction(Make.segment()).found is True
    assert p.Correction(None).found is False


def test_description_reward_is_the_mean_over_pairs() -> None:
    description = Make.description(steps=3)  # assignments 0, 3, 0 with rewards 0.1 and 0.4
    assert description.assignments.tolist() == [0, 3, 0]
    assert description.reward == pytest.approx((0.1 + 0.4 + 0.1) / 3)


def test_description_refuses() -> None:
    cluster = p.ClusterDescription(0, np.zeros(4), np.zeros(2), 0.5, 3)
    with _refused(r"description: assignments name clusters \[1, 2\] that are not described"):
        p.Description.from_clusters(np.array([0, 1, 2]), (cluster,))
    with _refused("description.assignments: expected 1 dimensions"):
        p.Description.from_clusters(np.zeros((2, 1), np.int64), (cluster,))
    with _refused("description.assignments: dtype float64 not allowed"):
        p.Description.from_clusters(np.zeros(2), (cluster,))
    with _refused("description.clusters: expected a tuple of ClusterDescription"):
        p.Description.from_clusters(np.zeros(2, np.int64), [cluster])  # type: ignore[arg-type]


def test_a_description_finds_the_row_of_a_cluster_id() -> None:
    description = Make.description()  # clusters 0 and 3
    assert (description.row(0), description.row(3)) == (0, 1)
    for absent in (1, 4, -1):
        with pytest.raises(KeyError):
            description.row(absent)


def test_a_descriptive_preference_compares_regions_or_its_named_clusters() -> None:
    first, second = Make.description(steps=3), Make.description(steps=4)  # cluster rewards 0.1 (id 0), 0.4 (id 3)
    regions = p.DescriptivePreference(p.Preference.SECOND, first, second)
    assert not regions.sampled and regions.rewards == (first.reward, second.reward)
    sampled = p.DescriptivePreference(p.Preference.FIRST, first, second, first_cluster=np.int64(3), second_cluster=0)
    assert sampled.sampled and sampled.rewards == (pytest.approx(0.4), pytest.approx(0.1))
    assert type(sampled.first_cluster) is int


@pytest.mark.parametrize(
    ("clusters", "fragment"),
    [
        ((3, None), "first_cluster and second_cluster name the judged cluster of each side: both or neither"),
        ((None, 0), "both or neither"),
        ((1, 0), "preference.first_cluster: cluster 1 is not among the first description's cluster_ids"),
        ((0, 7), "preference.second_cluster: cluster 7 is not among the second description's cluster_ids"),
        ((-1, 0), "preference.first_cluster: -1 must be at least 0"),
        ((True, 0), "preference.first_cluster: expected an integer, got bool"),
        ((0, 3.0), "preference.second_cluster: expected an integer, got float"),
        (("0", 3), "preference.first_cluster: expected an integer, got str"),
    ],
)
def test_a_descriptive_preference_refuses_clusters_it_does_not_describe(clusters: Any, fragment: str) -> None:
    with _refused(fragment):
        p.DescriptivePreference(p.Preference.FIRST, Make.description(), Make.description(), *clusters)


def test_only_a_reply_naming_judged_clusters_needs_schema_version_4() -> None:
    first, second = Make.description(), Make.description()
    regions = p.DescriptivePreferenceReply("q", "a", (p.DescriptivePreference(p.Preference.EQUAL, first, second), None))
    sampled = p.DescriptivePreferenceReply("q", "a", (None, p.DescriptivePreference(p.Preference.EQUAL, first, second,
                                                                                    3, 3)))  # fmt: skip
    query = p.DescriptivePreferenceQuery("q", "e", ((Make.segment(), Make.segment(seed=1)),))
    assert (p.schema_version_of(regions), p.schema_version_of(sampled)) == (3, 4)
    assert p.schema_version_of(query) == p.schema_version_of(Make.rating_query()) == 3
    assert p.schema_version_of(p.FeedbackRecord("e", query, sampled, 1.0, 0.5)) == 4
    assert p.SCHEMA_VERSIONS == (3, p.SCHEMA_VERSION) == (3, 4)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"cluster_id": -1}, "cluster.cluster_id: -1 must be at least 0"),
        ({"size": -1}, "cluster.size: -1 must be at least 0"),
        ({"reward": float("nan")}, "cluster.reward: must be finite"),
        ({"reward": "high"}, "cluster.reward: expected a number"),
        ({"mean_observation": np.array([np.inf])}, "cluster.mean_observation: contains NaN"),
        ({"mean_action": [0.0]}, "cluster.mean_action: expected a numpy array"),
    ],
)
def test_cluster_description_refuses(kwargs: dict[str, Any], fragment: str) -> None:
    fields = {"cluster_id": 0, "mean_observation": np.zeros(4), "mean_action": np.zeros(2), "reward": 0.0, "size": 1}
    with _refused(fragment):
        p.ClusterDescription(**{**fields, **kwargs})


def test_cluster_reward_is_stored_as_float() -> None:
    cluster = p.ClusterDescription(0, np.zeros(4), np.array(1.0), np.float32(0.5), 1)  # type: ignore[arg-type]
    assert type(cluster.reward) is float and cluster.mean_action.shape == ()


def test_error_reply_refuses_plain_strings_for_code() -> None:
    with _refused("code: expected an ErrorCode"):
        p.ErrorReply("q", "a", "internal", "m")  # type: ignore[arg-type]
    with _refused("message: expected a string"):
        p.ErrorReply("q", "a", p.ErrorCode.INTERNAL, None)  # type: ignore[arg-type]


def test_protocol_error_carries_code_and_query_id() -> None:
    error = p.DecodeError("boom", code=p.ErrorCode.OVERLOADED, query_id="q-1")
    assert (error.code, error.query_id, error.message) == (p.ErrorCode.OVERLOADED, "q-1", "boom")
    assert p.ValidationError("x").code is p.ErrorCode.BAD_REQUEST
    assert issubclass(p.DecodeError, p.ProtocolError) and issubclass(p.ValidationError, p.ProtocolError)


def test_enum_wire_values() -> None:
    assert [t.value for t in p.FeedbackType] == [
        "rating",
        "comparison",
        "demonstration",
        "correction",
        "description",
        "descriptive_preference",
    ]
    assert [v.value for v in p.Preference] == ["first", "second", "equal"]
    assert [b.value for b in p.Backend] == ["mujoco", "metaworld", "highway"]
    assert set(p.QUERY_TYPES) == set(p.FeedbackType)


def test_messages_are_frozen() -> None:
    reply = p.RatingReply("q", "a", (3,))
    with pytest.raises(AttributeError):
        reply.ratings = (4,)  # type: ignore[misc]


def test_numpy_integer_ratings_are_stored_as_python_ints() -> None:
    reply = p.RatingReply("q", "a", (np.int64(5), None))
    assert reply.ratings == (5, None) and type(reply.ratings[0]) is int


def test_cluster_views_of_discrete_descriptions_hold_arrays() -> None:
    description = p.Description(
        assignments=np.array([3, 3], np.int64),
        cluster_ids=np.array([3], np.int64),
        mean_observations=np.zeros((1, 5, 5)),
        mean_actions=np.array([2.5]),  # discrete: the mean action index
        rewards=np.array([0.2]),
        sizes=np.array([4], np.int64),
    )
    (cluster,) = description.clusters
    assert cluster.mean_action.shape == () and float(cluster.mean_action) == 2.5
    assert cluster.mean_observation.shape == (5, 5) and cluster.size == 4


@pytest.mark.parametrize("dtype", ["<f4", "<f8", ">f4", ">f8"])
@pytest.mark.parametrize("size", [1, 7, 5000])
def test_every_non_finite_value_is_found_wherever_it_is(dtype: str, size: int) -> None:
    rng = np.random.default_rng(size)
    finite = (rng.standard_normal(size) * 1e30).astype(dtype)
    finite[0] = np.finfo(dtype).max  # huge and tiny values are finite: 0 * x is still 0
    finite[-1] = np.finfo(dtype).smallest_subnormal
    check_array("x", finite)
    for bad in (np.nan, np.inf, -np.inf):
        for where in {0, size // 2, size - 1}:
            array = finite.copy()
            array[where] = bad
            with pytest.raises(p.ValidationError, match="NaN or infinite"):
                check_array("x", array.reshape(1, -1) if where % 2 else array)


def _description(**columns: Any) -> p.Description:
    base: dict[str, Any] = {
        "assignments": np.array([0, 2, 2, 5]),
        "cluster_ids": np.array([0, 2, 5]),
        "mean_observations": np.zeros((3, 4)),
        "mean_actions": np.zeros((3, 2)),
        "rewards": np.array([0.5, -1.0, 2.0]),
        "sizes": np.array([3, 0, 9]),
    }
    return p.Description(**{**base, **columns})


@pytest.mark.parametrize(
    ("columns", "fragment"),
    [
        ({"cluster_ids": np.array([0, 5, 2])}, "distinct and ascending"),
        ({"cluster_ids": np.array([0, 2, 2])}, "distinct and ascending"),
        ({"cluster_ids": np.array([-1, 2, 5]), "assignments": np.array([2])}, "non-negative"),
        ({"sizes": np.array([3, -1, 9])}, "description.sizes: must be non-negative"),
        ({"assignments": np.array([0, 6])}, r"assignments name clusters \[6\]"),
        ({"assignments": np.array([1, 2])}, r"assignments name clusters \[1\]"),
        ({"assignments": np.array([-3])}, r"assignments name clusters \[-3\]"),
        ({"rewards": np.array([0.5, np.nan, 2.0])}, "description.rewards: contains NaN"),
        ({"sizes": np.array([3, 0])}, "description.sizes: expected 3 rows"),
    ],
)
def test_description_columns_must_agree(columns: dict[str, Any], fragment: str) -> None:
    with pytest.raises(p.ValidationError, match=fragment):
        _description(**columns)


def test_descriptions_of_no_pairs_and_of_one_cluster() -> None:
    assert len(_description(assignments=np.zeros(0, np.int64)).cluster_ids) == 3
    one = _description(
        assignments=np.array([4, 4]),
        cluster_ids=np.array([4]),
        mean_observations=np.zeros((1, 4)),
        mean_actions=np.zeros((1, 2)),
        rewards=np.ones(1),
        sizes=np.ones(1, np.int64),
    )
    assert one.reward == 1.0


def test_status_details_hold_plain_values_and_numpy_scalars_travel_as_python_ones() -> None:
    details = {"n": np.int64(3), "gamma": np.float32(0.5), "latency": {"rating": [0.1, None, True, "x"]}}
    status = p.AnswererStatus("a1", "Hopper-v5", (), started_at=0.0, details=details)
    assert p.decode(p.encode(status)).details == {"n": 3, "gamma": 0.5, "latency": {"rating": [0.1, None, True, "x"]}}
    for bad, fragment in (
        ({"when": object()}, "status.details.when: object cannot travel"),
        ({"ids": {1, 2}}, "set cannot travel"),
        ({"raw": b"x"}, "bytes cannot travel"),
        ({"m": {1: 2}}, "status.details.m: keys must be strings"),
        ({"deep": [[[[[[[[[1]]]]]]]]]}, "nested deeper than 8"),
    ):
        with pytest.raises(p.ValidationError, match=fragment):
            p.AnswererStatus("a1", "Hopper-v5", (), started_at=0.0, details=bad)
