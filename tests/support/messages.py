"""Shared builders and checks for the protocol tests (imported by the test files of this folder)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from enum import Enum
from typing import Any

import msgpack
import numpy as np
import pytest

import protocol as p


class Make:
    """Factories of valid protocol objects (small, deterministic)."""

    @staticmethod
    def mujoco_state(elapsed: int = 0) -> p.SimState:
        return p.SimState(p.Backend.MUJOCO, elapsed, physics=np.linspace(-1.0, 1.0, 7))

    @staticmethod
    def metaworld_state(elapsed: int = 3) -> p.SimState:
        return p.SimState(
            p.Backend.METAWORLD,
            elapsed,
            physics=np.arange(9, dtype=np.float64) / 7.0,
            prev_obs=np.linspace(0.0, 1.0, 18),
            path_length=elapsed,
            task=np.array([0.05, 0.6, 0.02, 0.0, 0.84, 0.02]),
        )

    @staticmethod
    def highway_state(elapsed: int = 4) -> p.SimState:
        return p.SimState(
            p.Backend.HIGHWAY, elapsed, reset_seed=12345, action_history=np.arange(elapsed, dtype=np.int64) % 5
        )

    @staticmethod
    def segment(
        steps: int = 3,
        obs_shape: tuple[int, ...] = (4,),
        obs_dtype: Any = np.float32,
        act_dim: int | None = 2,
        act_dtype: Any = np.float32,
        start: p.SimState | None = None,
        seed: int = 0,
    ) -> p.Segment:
        """A segment; ``act_dim=None`` makes discrete ``(T,)`` int actions of ``act_dtype`` (int64 default)."""
        rng = np.random.default_rng(seed)
        observations = rng.normal(size=(steps, *obs_shape)).astype(obs_dtype)
        if act_dim is None:
            dtype = act_dtype if np.dtype(act_dtype).kind == "i" else np.int64
            actions = rng.integers(0, 5, size=steps).astype(dtype)
        else:
            actions = rng.uniform(-1, 1, size=(steps, act_dim)).astype(act_dtype)
        return p.Segment(observations, actions, start if start is not None else Make.mujoco_state())

    @staticmethod
    def description(steps: int = 3, obs_shape: tuple[int, ...] = (4,), discrete: bool = False) -> p.Description:
        assignments = (np.arange(steps, dtype=np.int64) % 2) * 3  # clusters 0 and 3
        mean_action = np.array(1.5) if discrete else np.array([0.25, -0.5])
        clusters = tuple(
            p.ClusterDescription(cid, np.full(obs_shape, cid / 3.0), mean_action, reward=0.1 * (cid + 1), size=10 + cid)
            for cid in (0, 3)
        )
        return p.Description.from_clusters(assignments, clusters)

    @staticmethod
    def rating_query(**segment_kwargs: Any) -> p.RatingQuery:
        return p.RatingQuery("q-1", "Hopper-v5", (Make.segment(**segment_kwargs), Make.segment(seed=1)))


def _messages() -> list[tuple[str, Callable[[], Any]]]:
    m = Make
    disc = {"act_dim": None, "start": m.highway_state()}
    return [
        ("rating.query/f32-continuous", lambda: p.RatingQuery("q-1", "Hopper-v5", (m.segment(), m.segment(seed=1)))),
        (
            "rating.query/f64-(T,5,5)-discrete-i8",
            lambda: p.RatingQuery("q-2", "highway-v0", (m.segment(obs_shape=(5, 5), obs_dtype=np.float64, **disc),)),
        ),
        (
            "rating.query/discrete-i4",
            lambda: p.RatingQuery("q-3", "highway-v0", (m.segment(act_dtype=np.int32, **disc),)),
        ),
        (
            "comparison.query",
            lambda: p.ComparisonQuery(
                "q-4",
                "Hopper-v5",
                (
                    (m.segment(seed=1), m.segment(seed=2)),
                    (m.segment(steps=1, obs_dtype=np.float64, act_dtype=np.float64), m.segment(steps=5, seed=3)),
                ),
            ),
        ),
        (
            "demonstration.query",
            lambda: p.DemonstrationQuery(
                "q-5",
                "any-env",
                (m.mujoco_state(), m.metaworld_state(), m.highway_state(0), m.highway_state()),
                horizon=50,
            ),
        ),
        (
            "correction.query/metaworld",
            lambda: p.CorrectionQuery(
                "q-6", "reach-v3", (m.segment(obs_shape=(39,), act_dim=4, start=m.metaworld_state()),)
            ),
        ),
        ("description.query", lambda: p.DescriptionQuery("q-7", "Hopper-v5", (m.segment(obs_shape=(5, 5)),))),
        (
            "descriptive_preference.query",
            lambda: p.DescriptivePreferenceQuery(
                "q-8", "highway-v0", ((m.segment(**disc), m.segment(seed=4, **disc)),)
            ),
        ),
        ("rating.reply/with-none", lambda: p.RatingReply("q-1", "a1", (1, None, 10, 7))),
        ("rating.reply/empty", lambda: p.RatingReply("q-1", "a1", ())),
        (
            "comparison.reply",
            lambda: p.ComparisonReply("q-4", "a1", (p.Preference.FIRST, p.Preference.SECOND, p.Preference.EQUAL, None)),
        ),
        (
            "demonstration.reply",
            lambda: p.DemonstrationReply(
                "q-5",
                "a1",
                (m.segment(steps=50), None, m.segment(steps=7, obs_shape=(5, 5), obs_dtype=np.float64, **disc)),
            ),
        ),
        (
            "correction.reply/found-notfound-skipped",
            lambda: p.CorrectionReply(
                "q-6",
                "a1",
                (
                    p.Correction(m.segment(obs_shape=(39,), act_dim=4, start=m.metaworld_state())),
                    p.Correction(None),
                    None,
                ),
            ),
        ),
        (
            "description.reply",
            lambda: p.DescriptionReply(
                "q-7", "a1", (m.description(obs_shape=(5, 5)), None, m.description(steps=4, discrete=True))
            ),
        ),
        (
            "descriptive_preference.reply",
            lambda: p.DescriptivePreferenceReply(
                "q-8",
                "a1",
                (
                    p.DescriptivePreference(p.Preference.SECOND, m.description(), m.description(steps=5)),
                    None,
                    p.DescriptivePreference(
                        p.Preference.EQUAL, m.description(discrete=True), m.description(discrete=True)
                    ),
                ),
            ),
        ),
        (
            "descriptive_preference.reply/sampled-clusters",
            lambda: p.DescriptivePreferenceReply(
                "q-8",
                "a1",
                (
                    p.DescriptivePreference(
                        p.Preference.FIRST, m.description(), m.description(steps=5), first_cluster=3, second_cluster=0
                    ),
                    None,
                    p.DescriptivePreference(p.Preference.EQUAL, m.description(), m.description()),
                ),
            ),
        ),
        *[
            (f"error/{code.value}", lambda code=code: p.ErrorReply("q-1", "a1", code, f"because {code.value}"))
            for code in p.ErrorCode
        ],
        ("error/unknown-query-id", lambda: p.ErrorReply("unknown", "a1", p.ErrorCode.BAD_REQUEST, "not valid msgpack")),
        (
            "feedback.record",
            lambda: p.FeedbackRecord(
                "Hopper-v5",
                p.RatingQuery("q-1", "Hopper-v5", (m.segment(),)),
                p.RatingReply("q-1", "a1", (None,)),
                answered_at=1_700_000_000.125,
                latency_s=0.0625,
            ),
        ),
        (
            "feedback.record/correction",
            lambda: p.FeedbackRecord(
                "Hopper-v5",
                p.CorrectionQuery("q-6", "Hopper-v5", (m.segment(),)),
                p.CorrectionReply("q-6", "a1", (p.Correction(None),)),
                answered_at=1.5,
                latency_s=2.0,
            ),
        ),
        (
            "feedback.record/sampled-clusters",
            lambda: p.FeedbackRecord(
                "highway-v0",
                p.DescriptivePreferenceQuery("q-8", "highway-v0", ((m.segment(**disc), m.segment(seed=4, **disc)),)),
                p.DescriptivePreferenceReply(
                    "q-8",
                    "a1",
                    (p.DescriptivePreference(p.Preference.SECOND, m.description(), m.description(), 0, 3),),
                ),
                answered_at=2.5,
                latency_s=0.125,
            ),
        ),
        (
            "status",
            lambda: p.AnswererStatus(
                "a1",
                "Hopper-v5",
                tuple(p.FeedbackType),
                started_at=1_700_000_000.5,
                details={
                    "calibration_size": 2000,
                    "clusters": 100,
                    "experts": ["sac", "ppo"],
                    "mean_latency_s": 0.01,
                    "nested": {"ok": True},
                },
            ),
        ),
        ("status/no-types", lambda: p.AnswererStatus("a2", "highway-v0", (), started_at=0.0)),
    ]


MESSAGES = _messages()


def assert_same(a: Any, b: Any, path: str = "message") -> None:
    """Deep equality of protocol objects; arrays must match in dtype, shape and every bit."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), f"{path}: {type(b).__name__} is not an array"
        assert a.dtype == b.dtype, f"{path}: dtype {b.dtype} != {a.dtype}"
        assert a.shape == b.shape, f"{path}: shape {b.shape} != {a.shape}"
        assert a.tobytes() == b.tobytes(), f"{path}: array bits differ"
        return
    assert type(a) is type(b), f"{path}: {type(b).__name__} is not {type(a).__name__}"
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, tuple | list):
        assert len(a) == len(b), f"{path}: length {len(b)} != {len(a)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: keys {sorted(b)} != {sorted(a)}"
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, Enum):
        assert a is b, f"{path}: {b!r} is not {a!r}"
    else:
        assert a == b, f"{path}: {b!r} != {a!r}"


def to_wire(message: Any) -> dict[str, Any]:
    """The plain msgpack structure of an encoded message, to tamper with."""
    wire = msgpack.unpackb(p.encode(message), raw=False)
    assert isinstance(wire, dict)
    return wire


def pack(wire: Any) -> bytes:
    return msgpack.packb(wire, use_bin_type=True)


def expect_decode_error(data: bytes, code: p.ErrorCode, *fragments: str) -> p.DecodeError:
    """Decode ``data``, which must fail with ``code`` and a message containing every fragment."""
    with pytest.raises(p.DecodeError) as info:
        p.decode(data)
    error = info.value
    assert error.code is code, f"code {error.code} != {code}: {error.message}"
    for fragment in fragments:
        assert fragment in error.message, f"{fragment!r} not in {error.message!r}"
    return error


def wire_array(array: np.ndarray) -> dict[str, Any]:
    """An array map as the codec writes it, without the codec's checks (so NaN and inf pass)."""
    little = array.astype(array.dtype.newbyteorder("<"))
    return {"dtype": little.dtype.str, "shape": list(array.shape), "data": little.tobytes()}
