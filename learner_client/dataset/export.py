"""``learner-client export``: a run directory's labelled data as Parquet files (docs/data.md).

One file per table, each readable alone (``pandas.read_parquet``, ``datasets.load_dataset("parquet",
...)``): ``<type>.parquet`` for each of the six feedback types, ``segments.parquet``,
``queries.parquet``, ``answerers.parquet`` and ``run.parquet``. Every column's description is in
the file's schema (``pyarrow.parquet.read_schema(path).field(name).metadata``).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from learner_client.dataset.columns import ndim_of
from learner_client.dataset.labels import label_tables
from learner_client.dataset.metadata import RunFacts, answerers_table, queries_table, run_table
from learner_client.dataset.segments import Replayer, segment_rows, segments_table
from learner_client.feedback.records import FeedbackStore, SeenStatus
from simulation.simulators import make_simulator

DEFAULT_GAMMA = 0.99
"""The discount when neither the answerers nor the environment's expert recipe name one (the
oracle's own default, ``WorldConfig.default_gamma``)."""


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote.

    Attributes:
        out_dir: the directory of the files.
        rows: rows per table (``<table>.parquet``).
        true_sources: segments per ``segments.true_source`` ("none": not replayed).
    """

    out_dir: Path
    rows: dict[str, int]
    true_sources: dict[str, int]

    def describe(self) -> str:
        tables = ", ".join(f"{name} {n}" for name, n in self.rows.items())
        sources = ", ".join(f"{n} {source}" for source, n in self.true_sources.items()) or "no segments"
        return f"wrote {self.out_dir}: rows per table: {tables}; true rewards of segments: {sources}"


def export_run(run_dir: Path, out_dir: Path, *, replay: bool = True, gamma: float | None = None) -> ExportSummary:
    """Write the run's labelled data to ``out_dir`` (created; files of the same names replaced).

    Args:
        run_dir: a learner's run directory (``feedback.sqlite``, ``config.json``, ``summary.json``).
        out_dir: where the Parquet files go.
        replay: replay the segments the learner did not record (an answerer's behaviour, runs from
            before recordings) for their true rewards and next observations.
        gamma: the discount of true discounted returns (None: the answerers', else the expert recipe's).

    Raises:
        FileNotFoundError: the run directory has no feedback database.
        ValueError: the run names no environment (no config.json and no queries), or an unknown
            one, or its database is newer than this code.
    """
    db = run_dir / "feedback.sqlite"
    if not db.is_file():
        raise FileNotFoundError(f"no feedback database at {db}")
    store = FeedbackStore(db)  # brings an older layout up to date (its labels become columns)
    try:
        answers, recordings = list(store.answers()), store.recordings()
        log, statuses = store.query_log(), store.answerer_statuses()
    finally:
        store.close()
    config, summary = _read_json(run_dir / "config.json"), _read_json(run_dir / "summary.json")
    env_id = str(config.get("env_id") or next((a.query.env_id for a in answers), ""))
    if not env_id:
        raise ValueError(f"{run_dir} names no environment: it has no config.json and no answered query")
    discount, gamma_source = _gamma(gamma, statuses, env_id)
    sim = make_simulator(env_id)
    try:
        segments = segment_rows(answers, recordings, Replayer(sim) if replay else None)
        facts = RunFacts(run_dir, env_id, config, summary, discount, gamma_source, replay, time.time())
        obs_ndim = ndim_of([s.segment.observations for s in segments], 2) - 1
        tables: dict[str, pa.Table] = {
            **{t.value: labelled for t, labelled in label_tables(answers, obs_ndim).items()},
            "segments": segments_table(segments, discount),
            "queries": queries_table(log),
            "answerers": answerers_table(statuses),
            "run": run_table(facts, sim),
        }
    finally:
        sim.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, written in tables.items():
        _write(written, out_dir / f"{name}.parquet")
    sources = Counter("none" if s.outcome.source is None else s.outcome.source.value for s in segments)
    return ExportSummary(out_dir, {name: t.num_rows for name, t in tables.items()}, dict(sources))


def _gamma(given: float | None, statuses: list[SeenStatus], env_id: str) -> tuple[float, str]:
    """The discount and where it comes from: given, the answerers' (when they agree), the recipe's."""
    if given is not None:
        return given, "given"
    reported = {float(g) for s in statuses if isinstance(g := s.status.details.get("gamma"), int | float)}
    if len(reported) == 1:
        return reported.pop(), "answerer_status"
    from experts.recipes import load_recipes  # imports torch (for its activations): only when needed

    recipe = load_recipes().get(env_id)
    return (recipe.gamma, "expert_recipe") if recipe is not None else (DEFAULT_GAMMA, "default")


def _read_json(path: Path) -> dict[str, object]:
    if not path.is_file():
        return {}
    data = json.loads(path.read_text())
    return data if isinstance(data, dict) else {}


def _write(written: pa.Table, path: Path) -> None:
    """Whole or absent: a reader never sees half a file."""
    partial = path.with_name(path.name + ".partial")
    pq.write_table(written, partial)
    os.replace(partial, path)
