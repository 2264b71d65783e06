"""``learner-client export``: a small real run directory (segments recorded by the learner's own
environment, queries built by its planner's ``build_query``, answered by an in-process oracle with
the shipped experts, all kept in a real ``FeedbackStore``) exported to Parquet, read back with
pandas, ``datasets`` and pyarrow, compared with what the run directory holds, and turned into
imitation's trajectory fields; and what the learner keeps for it while it runs (the planner over
a real dispatcher and Zenoh)."""

from __future__ import annotations

import itertools
import json
import shutil
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import datasets
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import zenoh

from experts import SHIPPED_EXPERT_DIR
from ground_truth.config import WorldConfig
from learner_client.agent.envs import RecordingEnv
from learner_client.config import FeedbackSchedule, LearnerConfig
from learner_client.dataset.export import ExportSummary, export_run
from learner_client.dataset.imitation import trajectory_fields_of
from learner_client.dataset.labels import label_tables
from learner_client.dataset.segments import Replayer, Role, TrueSource, segment_id
from learner_client.feedback.answer_labels import item_labels
from learner_client.feedback.dispatcher import QueryDispatcher
from learner_client.feedback.planner import QueryPlanner
from learner_client.feedback.records import Answered, FeedbackStore
from learner_client.feedback.selection import SegmentChoice, TypeChoice, TypeChooser, build_query
from learner_client.reward.joint import JointReward
from learner_client.segments import RecordedSegment, SegmentPool
from oracle_server.config import OracleConfig
from oracle_server.oracle import Oracle
from oracle_server.teacher import TeacherConfig
from protocol import (
    AnswererStatus,
    DescriptivePreference,
    DescriptivePreferenceReply,
    FeedbackRecord,
    FeedbackType,
    Query,
    RatingQuery,
    RatingReply,
    Segment,
)
from protocol.kinds import asked_items
from simulation.segments import discounted_return
from simulation.simulators import make_simulator
from tests.support.answerers import FAST, Answers, ScriptedAnswerer, wait_until
from tests.support.tables import read_parquet

ENV = "Hopper-v5"
STEPS = 10
TABLES = {*(t.value for t in FeedbackType), "segments", "queries", "answerers", "run"}


@dataclass
class Run:
    """The run directory, what was recorded for each query's items, and the oracle's status."""

    run_dir: Path
    out: Path
    summary: ExportSummary
    items: dict[str, list[tuple[RecordedSegment, ...]]]
    unrecorded: set[str]
    status: dict[str, object]
    gamma: float


def record_segments(n: int, seed: int = 5) -> list[RecordedSegment]:
    """Random behaviour through the learner's own RecordingEnv, as the agent's process records it."""
    found: list[RecordedSegment] = []
    env = RecordingEnv(ENV, segment_length=STEPS, sink=found.append, seed=seed)
    env.action_space.seed(seed)
    env.reset()
    while len(found) < n:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    env.close()
    return found


@pytest.fixture(scope="module")
def recorded() -> list[RecordedSegment]:
    return record_segments(40)


@pytest.fixture(scope="module")
def run(recorded: list[RecordedSegment], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Run]:
    """A run directory with one answered query of each type (some items skipped or not found, as
    the oracle decides), one answered before recordings existed, a shared one, a pending and a
    failed one; exported once."""
    root = tmp_path_factory.mktemp("dataset")
    world = WorldConfig(env_id=ENV, expert_dir=SHIPPED_EXPERT_DIR, state_dir=root / "oracle", n_workers=0,
                        n_clusters=20, segment_length=STEPS, calibration_steps=200,
                        calibration_segments=10)  # fmt: skip
    teacher = TeacherConfig(skip_quantile=0.05)  # noiseless (its behaviour replays), and it skips some items
    oracle = Oracle.create(OracleConfig(world, teacher=teacher), "dataset-oracle")
    run_dir = root / "run"
    config = LearnerConfig(env_id=ENV, run_dir=run_dir, seed=3, budget=40, segment_length=STEPS)
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(asdict(config), indent=2, default=str))  # as run_learner does
    finished = {"timesteps": 1234, "final_return": 56.5, "feedback": {"rating": 4}}
    (run_dir / "summary.json").write_text(json.dumps(finished))
    store = FeedbackStore(run_dir / "feedback.sqlite")
    pool = iter(recorded)
    items: dict[str, list[tuple[RecordedSegment, ...]]] = {}

    def take(feedback_type: FeedbackType, n: int) -> list[tuple[RecordedSegment, ...]]:
        per_item = 2 if feedback_type in (FeedbackType.COMPARISON, FeedbackType.DESCRIPTIVE_PREFERENCE) else 1
        return [tuple(next(pool) for _ in range(per_item)) for _ in range(n)]

    def ask(query_id: str, feedback_type: FeedbackType, n: int, *, keep: bool = True) -> Query:
        items[query_id] = take(feedback_type, n)
        query = build_query(query_id, ENV, feedback_type, items[query_id])
        store.add_query(query, n)
        if keep:
            store.add_recordings(query, items[query_id])
        assert store.answered(oracle.answer(query), latency_s=0.01 * n)
        return query

    try:
        for feedback_type in FeedbackType:
            ask(feedback_type.value, feedback_type, 3)
        ask("old-rating", FeedbackType.RATING, 2, keep=False)  # as asked before the learner kept recordings
        items["shared"] = take(FeedbackType.COMPARISON, 1)
        shared = build_query("shared", ENV, FeedbackType.COMPARISON, items["shared"])
        assert store.add_shared(FeedbackRecord(ENV, shared, oracle.answer(shared), time.time(), 0.02))
        store.add_query(build_query("pending", ENV, FeedbackType.RATING, take(FeedbackType.RATING, 1)), 1)
        store.add_query(build_query("failed", ENV, FeedbackType.RATING, take(FeedbackType.RATING, 1)), 1)
        store.failed("failed", "bad_request: refused")
        status = oracle.status()
        store.add_answerer_status(AnswererStatus(oracle.answerer_id, ENV, oracle.feedback_types, time.time(), status))
        gamma = oracle.world.calibration.gamma
    finally:
        store.close()
        oracle.close()
    summary = export_run(run_dir, root / "export")
    yield Run(run_dir, root / "export", summary, items, {"old-rating", "shared"}, status, gamma)


def read(run: Run, table: str) -> pd.DataFrame:
    return read_parquet(run.out / f"{table}.parquet")


def answers_of(run: Run) -> list[Answered]:
    store = FeedbackStore(run.run_dir / "feedback.sqlite")
    try:
        return list(store.answers())
    finally:
        store.close()


# --- loading ------------------------------------------------------------------------------------


def test_every_table_loads_with_pandas_and_datasets(run: Run, tmp_path: Path) -> None:
    assert {p.stem for p in run.out.glob("*.parquet")} == TABLES
    assert run.summary.rows == {name: len(read(run, name)) for name in TABLES}
    for name in TABLES:
        loaded = datasets.load_dataset("parquet", data_files=str(run.out / f"{name}.parquet"), cache_dir=str(tmp_path))
        assert loaded["train"].num_rows == run.summary.rows[name], name
    comparisons = datasets.load_dataset("parquet", data_files=str(run.out / "comparison.parquet"),
                                        cache_dir=str(tmp_path))["train"]  # fmt: skip
    assert set(comparisons["preference"]) <= {"first", "second", "equal", None}
    segments = datasets.load_dataset("parquet", data_files=str(run.out / "segments.parquet"), cache_dir=str(tmp_path))
    first = segments["train"][0]
    assert np.asarray(first["observations"]).shape == (first["length"], 11)  # nested lists, as numpy reads them


def test_every_column_says_what_it_is(run: Run) -> None:
    for name in TABLES:
        schema = pq.read_schema(run.out / f"{name}.parquet")
        assert schema.metadata[b"table"] == name.encode() and schema.metadata[b"format_version"] == b"1"
        undescribed = [f.name for f in schema if not (f.metadata or {}).get(b"description")]
        assert undescribed == [], name


# --- round trip: the same labels, segments and metadata as the run directory ------------------------


def test_labels_round_trip(run: Run) -> None:
    segments = set(read(run, "segments")["segment_id"])
    answers = answers_of(run)
    for feedback_type in FeedbackType:
        table = read(run, feedback_type.value)
        expected = [(a.query.query_id, label) for a in answers if a.query.feedback_type is feedback_type
                    for label in item_labels(a.reply)]  # fmt: skip
        assert len(table) == len(expected) > 0, feedback_type
        for row, (query_id, label) in zip(table.to_dict("records"), expected, strict=True):
            assert (row["query_id"], row["item"], row["skipped"]) == (query_id, label.item, label.skipped)
            for column in ("rating", "preference", "found", "steps"):
                if column in row:
                    value = getattr(label, column)
                    assert _none(row[column]) == (value.value if hasattr(value, "value") else value), column
            ids = [row[c] for c in row if c.endswith("segment_id") and row[c] is not None]
            assert set(ids) <= segments, ids
    skipped = pd.concat([read(run, t.value)[["skipped"]] for t in FeedbackType])["skipped"]
    assert 0 < skipped.sum() < len(skipped)  # some items skipped: their labels are null
    assert read(run, "rating").query("skipped")["rating"].isna().all()
    ratings = read(run, "rating")
    assert set(ratings["rating"].dropna()) <= set(range(1, 11)) and ratings["answerer"].eq("dataset-oracle").all()
    (answered,) = [a for a in answers if a.query.query_id == "description"]
    item, first = next((i, d) for i, d in enumerate(answered.reply.descriptions) if d is not None)
    description = read(run, "description").iloc[item]
    assert description["reward"] == pytest.approx(first.reward)
    np.testing.assert_array_equal(description["assignments"], first.assignments)
    np.testing.assert_array_equal(description["cluster_rewards"], first.rewards)
    np.testing.assert_array_equal(np.stack(description["cluster_mean_observations"]), first.mean_observations)


def test_a_preference_between_sampled_clusters_names_them_in_its_table(run: Run) -> None:
    assert read(run, "descriptive_preference")[["first_cluster", "second_cluster"]].isna().all().all()  # regions
    (answered,) = [a for a in answers_of(run) if a.query.query_id == "descriptive_preference"]
    assert isinstance(answered.reply, DescriptivePreferenceReply)
    judged = next(j for j in answered.reply.preferences if j is not None)
    clusters = int(judged.first.cluster_ids[-1]), int(judged.second.cluster_ids[0])
    sampled = DescriptivePreference(judged.preference, judged.first, judged.second, *clusters)
    reply = replace(answered.reply, preferences=(sampled, None, None))
    table = label_tables([replace(answered, reply=reply)], obs_ndim=1)[FeedbackType.DESCRIPTIVE_PREFERENCE]
    rows = table.to_pylist()
    assert [(r["first_cluster"], r["second_cluster"]) for r in rows] == [clusters, (None, None), (None, None)]
    assert rows[0]["first_cluster_ids"] == judged.first.cluster_ids.tolist()


def test_segments_round_trip(run: Run) -> None:
    segments = read(run, "segments").set_index("segment_id")
    answers = {a.query.query_id: a for a in answers_of(run)}
    for query_id, items in run.items.items():
        if query_id not in answers or query_id == FeedbackType.DEMONSTRATION.value:
            continue  # a demonstration asks about start states; pending and failed queries are not labelled
        query = answers[query_id].query
        for item, recordings in enumerate(items):
            roles = ["first", "second"] if len(recordings) == 2 else ["segment"]
            for role, recorded, asked in zip(roles, recordings, _asked_segments(query, item), strict=True):
                row = segments.loc[segment_id(query_id, item, Role(role))]
                np.testing.assert_array_equal(np.stack(row["observations"]), asked.observations)
                np.testing.assert_array_equal(np.stack(row["actions"]), asked.actions)
                np.testing.assert_array_equal(row["start_physics"], asked.start.physics)
                assert row["start_elapsed_steps"] == asked.start.elapsed_steps and row["source"] == "agent"
                # recorded by the agent, or replayed for an older run: the same true rewards either way
                assert row["true_source"] == ("replayed" if query_id in run.unrecorded else "recorded")
                np.testing.assert_allclose(row["true_rewards"], recorded.true_rewards, rtol=0, atol=1e-9)
                np.testing.assert_allclose(row["next_observation"], recorded.next_observation, rtol=0, atol=1e-9)  # type: ignore[arg-type]
                assert bool(row["terminated"]) is recorded.terminated
                assert row["true_return"] == pytest.approx(recorded.true_rewards.sum())
                discounted = discounted_return(recorded.true_rewards, run.gamma)
                assert row["true_discounted_return"] == pytest.approx(discounted)
    shown = segments[segments["source"] == "answerer"]
    assert set(shown["role"]) <= {"demonstration", "correction"} and len(shown) >= 3
    assert (shown["true_source"] == "replayed").all()  # a noiseless oracle's behaviour replays exactly


def test_metadata_round_trip(run: Run) -> None:
    store = FeedbackStore(run.run_dir / "feedback.sqlite")
    try:
        log = store.query_log()
    finally:
        store.close()
    queries = read(run, "queries")
    assert queries["query_id"].tolist() == [q.query_id for q in log]
    assert queries["status"].tolist() == [q.status.value for q in log]
    assert dict(zip(queries["query_id"], queries["origin"], strict=True))["shared"] == "shared"
    answered = queries[queries["status"] == "answered"]
    assert (answered["latency_s"] > 0).all() and (answered["answerer"] == "dataset-oracle").all()
    assert queries.set_index("query_id").loc["failed", "error"] == "bad_request: refused"

    (answerer,) = read(run, "answerers").to_dict("records")
    assert answerer["answerer"] == "dataset-oracle" and answerer["env_id"] == ENV
    for key in ("beta", "teacher_seed", "equal_fraction", "gamma", "rating_std"):
        assert answerer[key] == run.status[key], key
    np.testing.assert_array_equal(answerer["rating_edges"], run.status["rating_edges"])
    assert json.loads(answerer["answered"]) == run.status["answered"]  # a map: JSON text

    (facts,) = read(run, "run").to_dict("records")
    assert (facts["env_id"], facts["env_name"], facts["env_version"]) == (ENV, "Hopper", 5)
    assert (facts["env_backend"], facts["max_episode_steps"]) == ("mujoco", 1000)
    assert (list(facts["observation_shape"]), list(facts["action_shape"]), facts["action_n"]) == ([11], [3], None)
    assert (facts["gamma"], facts["gamma_source"]) == (run.gamma, "answerer_status")
    assert (facts["config_seed"], facts["config_budget"], facts["config_env_id"]) == (3, 40, ENV)
    assert facts["summary_final_return"] == 56.5 and json.loads(facts["summary_feedback"]) == {"rating": 4}
    assert facts["database_layout"] == 1 and facts["replayed"]


# --- imitation's trajectories ----------------------------------------------------------------------


def test_every_segment_with_an_end_becomes_an_imitation_trajectory(run: Run) -> None:
    rows = pq.read_table(run.out / "segments.parquet").to_pylist()
    from_pandas = read(run, "segments").to_dict("records")
    assert {r["true_source"] for r in rows} == {"recorded", "replayed"}
    for row, same in zip(rows, from_pandas, strict=True):
        for fields in (trajectory_fields_of(row), trajectory_fields_of(same)):  # lists, and pandas' arrays
            assert set(fields) == {"obs", "acts", "infos", "terminal", "rews"}  # TrajectoryWithRew(**fields)
            assert len(fields["obs"]) == len(fields["acts"]) + 1 == row["length"] + 1
            assert fields["rews"].shape == (len(fields["acts"]),) and fields["rews"].dtype.kind == "f"
            np.testing.assert_array_equal(fields["obs"][:-1], np.asarray(row["observations"]))
            np.testing.assert_array_equal(fields["obs"][-1], np.asarray(row["next_observation"]))
            assert fields["terminal"] is bool(row["terminated"]) and fields["infos"] is None
    demonstration = next(r for r in rows if r["role"] == "demonstration")
    assert "rews" not in trajectory_fields_of({**demonstration, "true_rewards": None}, with_rewards=False)
    with pytest.raises(ValueError, match="has no true rewards"):
        trajectory_fields_of({**demonstration, "true_rewards": None})
    with pytest.raises(ValueError, match="has no next_observation"):
        trajectory_fields_of({**demonstration, "next_observation": None})


# --- replay, the agent's recordings, the command line ----------------------------------------------


def test_behaviour_that_does_not_replay_gets_no_true_rewards(recorded: list[RecordedSegment]) -> None:
    sim = make_simulator(ENV)
    try:
        replayer = Replayer(sim)
        segment = recorded[0].segment
        replayed = replayer(segment)
        assert replayed.source is TrueSource.REPLAYED
        np.testing.assert_array_equal(replayed.true_rewards, recorded[0].true_rewards)  # type: ignore[arg-type]
        noisy = Segment(segment.observations + 0.01, segment.actions, segment.start)  # a noisy demonstration's
        assert replayer(noisy).source is TrueSource.DOES_NOT_REPLAY and replayer(noisy).true_rewards is None
    finally:
        sim.close()


def test_the_agent_records_the_observation_after_each_segment(recorded: list[RecordedSegment]) -> None:
    follows = [(a, b) for a, b in itertools.pairwise(recorded) if b.episode_step == a.episode_step + len(a.segment)]
    assert len(follows) >= 3
    for before, after in follows:  # the next segment starts where the one before it ended
        np.testing.assert_array_equal(before.next_observation, after.segment.observations[0])  # type: ignore[arg-type]
        assert before.terminated is False
    assert any(r.terminated for r in recorded)  # random Hopper falls: those segments end the episode


def test_a_run_from_before_recordings_exports_the_same_with_replayed_returns(run: Run, tmp_path: Path) -> None:
    old = tmp_path / "old-run"
    shutil.copytree(run.run_dir, old)
    with sqlite3.connect(old / "feedback.sqlite") as db:  # the layout before labels and recordings were kept
        db.executescript(
            "DROP TABLE labels; DROP TABLE recordings; DROP TABLE answerer_status; PRAGMA user_version = 0;"
        )
    export_run(old, tmp_path / "out")
    for feedback_type in FeedbackType:  # the same labels
        pd.testing.assert_frame_equal(read_parquet(tmp_path / "out" / f"{feedback_type.value}.parquet"),
                                      read(run, feedback_type.value))  # fmt: skip
    then, now = read(run, "segments"), read_parquet(tmp_path / "out" / "segments.parquet")
    assert (now["true_source"] == "replayed").all()  # every segment replays: the same true rewards and ends
    for column in ("segment_id", "observations", "true_rewards", "next_observation", "terminated"):
        pd.testing.assert_series_equal(now[column], then[column])
    assert now["episode_step"].isna().all()  # only the agent knew it
    facts = read_parquet(tmp_path / "out" / "run.parquet").iloc[0]
    assert (facts["gamma"], facts["gamma_source"]) == (run.gamma, "expert_recipe")  # no status was kept
    assert len(read_parquet(tmp_path / "out" / "answerers.parquet")) == 0


@pytest.mark.slow  # two commands, each importing the simulators
def test_the_command_line_exports_and_says_what_is_wrong(run: Run, tmp_path: Path) -> None:
    command = [sys.executable, "-m", "learner_client.cli", "export", "--run-dir", str(run.run_dir)]
    done = subprocess.run([*command, "--out", str(tmp_path / "out"), "--no-replay", "--gamma", "0.5"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "segments" in done.stdout and "recorded" in done.stdout
    segments = read_parquet(tmp_path / "out" / "segments.parquet")
    assert segments.loc[segments["source"] == "answerer", "true_source"].isna().all()  # not replayed
    facts = read_parquet(tmp_path / "out" / "run.parquet").iloc[0]
    assert (facts["gamma"], facts["gamma_source"], facts["replayed"]) == (0.5, "given", False)
    missing = subprocess.run([*command[:-1], str(tmp_path / "nothing"), "--out", str(tmp_path / "x")],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
    assert missing.returncode == 2 and "no feedback database" in missing.stderr


def test_the_planner_keeps_recordings_and_the_answerers_status(
    sessions: tuple[zenoh.Session, zenoh.Session], recorded: list[RecordedSegment], tmp_path: Path
) -> None:
    learner, answerer_session = sessions

    def script(query: RatingQuery, _: int) -> RatingReply:
        return RatingReply(query.query_id, "scripted", ratings=(5,) * len(query.segments))

    answerer = ScriptedAnswerer(answerer_session, script)
    store = FeedbackStore(tmp_path / "feedback.sqlite")
    answers = Answers()
    dispatcher = QueryDispatcher(learner, ENV, store, answers, config=FAST)
    pool = SegmentPool(holdout_every=0)
    for segment in recorded[:8]:
        pool.add(segment)
    schedule = FeedbackSchedule(budget=8, total_timesteps=1000, initial_fraction=1.0)
    chooser = TypeChooser((FeedbackType.RATING,), TypeChoice.ROUND_ROBIN)
    planner = QueryPlanner(ENV, pool, schedule, chooser, SegmentChoice.RANDOM, items_per_query=4, max_in_flight=8,
                           dispatcher=dispatcher, joint_reward=JointReward())  # fmt: skip
    try:
        wait_until(lambda: FeedbackType.RATING in dispatcher.served_types())
        assert planner.plan(step=0) == 2
        wait_until(lambda: len(answers.got) == 2)
        kept, by_observations = store.recordings(), {r.segment.observations.tobytes(): r for r in recorded[:8]}
        assert len(kept) == 8
        for answered in store.answers():
            for item, segment in enumerate(answered.query.segments):  # type: ignore[union-attr]
                recording = kept[(answered.query.query_id, item, 0)]
                original = by_observations[segment.observations.tobytes()]
                np.testing.assert_array_equal(recording.true_rewards, original.true_rewards)
                np.testing.assert_array_equal(recording.next_observation, original.next_observation)  # type: ignore[arg-type]
                assert recording.terminated is original.terminated
        (seen,) = store.answerer_statuses()
        assert seen.status.answerer == "scripted" and seen.status.feedback_types == (FeedbackType.RATING,)
        planner.plan(step=0)  # read again only after STATUS_EVERY_S
        assert len(store.answerer_statuses()) == 1
    finally:
        dispatcher.close()
        answerer.close()
        store.close()


def _asked_segments(query: Query, item: int) -> tuple[Segment, ...]:
    asked = asked_items(query)[item]
    return asked if isinstance(asked, tuple) else (asked,)  # type: ignore[return-value]


def _none(value: object) -> object:
    """pandas' missing values (NaN in a float column, None in others) as None."""
    return None if value is None or (isinstance(value, float) and np.isnan(value)) else value
