"""A resumed run keeps its own settings: a run directory's ``config.json`` says what the run trained
with, and a command that would go on with other settings is refused unless it says so.

Why: a resume takes the command's settings, and a default that changed between two versions (the
validation gates' types and the survival shift's clip did, at H7 and H9g) would silently switch a
half-trained run to the new one, under the old run's name. What may change freely is how long the
run goes on and with how much feedback, and where and how it talks to its answerers. A true-reward
run is defined by its agent alone: the feedback settings do not touch it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common import settings
from learner_client.config import LearnerConfig, RewardSource
from protocol import FeedbackType

CONFIG_FILE = "config.json"
STATE_FILES = ("agent.zip", "feedback.sqlite")
"""A run directory holding either has trained or asked something: its settings are the run's."""
RESUMES_FILE = "resumes.jsonl"
"""One line per resume whose settings differed from the run's, appended: what changed and from when."""

FREE_TO_CHANGE = frozenset({
    "total_timesteps", "budget",  # extend a run
    "run_dir", "connect", "listen", "mode", "zenoh_config", "namespace", "answerers",  # where its answerers are
    "query_timeout_s", "query_deadline_s",  # how long it waits for them
    "log_interval", "checkpoint_every", "progress_bar", "accept_changed_settings",  # what it writes and shows
})  # fmt: skip
"""Settings a resume may change without ``--accept-changed-settings``."""

AGENT_SETTINGS = frozenset({"env_id", "algorithm", "seed", "n_envs", "reward"})
"""All that defines a true-reward run."""

BEFORE_THE_SETTING: dict[str, Any] = {
    "reward_clip": True,  # the survival shift was clipped at 0 until H9g
    "gate_types": [t.value for t in FeedbackType],  # the gates were measured on every type's items until H9g
    "type_progress": False,  # the chooser had no progress factor until H9i
    "shift_after_termination": False,  # a learnt shift was paid from the first fit until H9l
}
"""What a run whose ``config.json`` predates a setting did, where today's default does otherwise (``config.json``
form): resumed with today's default, such a run would switch silently. A setting whose default changes after it
came needs an entry here."""

ONLY_WITH: dict[str, str] = {"shift_after_termination": "learn_shift"}
"""Settings that change nothing unless another is on: changing one is free where that one is off, in the run and
now (a fixed-shift run that predates ``shift_after_termination`` resumes without being asked)."""


@dataclass(frozen=True)
class SettingChange:
    name: str
    run: Any
    """The run's value, as its ``config.json`` holds it (with ``recorded`` False: what it did before the setting
    came, ``BEFORE_THE_SETTING``, or None)."""
    now: Any
    """This command's, the same way."""
    recorded: bool = True
    """False: the run's ``config.json`` has no such setting (the run predates it)."""

    def describe(self) -> str:
        flag = settings.flag_of(LearnerConfig, self.name)
        if not self.recorded:
            then = "" if self.run is None else f"; it ran as {_show(self.run)}"
            return f"{flag}: not recorded (the run predates it{then}), now {_show(self.now)}"
        return f"{flag}: the run's {_show(self.run)}, now {_show(self.now)}"


class ChangedSettingsError(ValueError):
    """A resume would change settings that define what the run learns."""

    def __init__(self, run_dir: Path, changes: list[SettingChange]) -> None:
        self.run_dir, self.changes = run_dir, changes
        listed = "; ".join(change.describe() for change in changes)
        # its config.toml predates these too: what the run did then is given as options
        then = [arg for c in changes if not c.recorded for arg in settings.command_line(LearnerConfig, c.name, c.run)]
        also = f" {' '.join(then)}" if then else ""
        super().__init__(
            f"{run_dir} holds a run with other settings ({listed}). To go on with the run's own settings, pass "
            f"--config {run_dir / 'config.toml'}{also} (options after it still apply); to go on with these, add "
            "--accept-changed-settings (the changes are kept in resumes.jsonl); or start a new --run-dir"
        )


def as_json(config: LearnerConfig) -> dict[str, Any]:
    """The settings as ``config.json`` holds them (enums as their values, paths and tuples as text and lists)."""
    loaded: dict[str, Any] = json.loads(json.dumps(asdict(config), default=str))
    return loaded


def write_config(config: LearnerConfig) -> None:
    (config.run_dir / CONFIG_FILE).write_text(json.dumps(asdict(config), indent=2, default=str))


def changed_settings(config: LearnerConfig) -> tuple[list[SettingChange], list[SettingChange]]:
    """This command's settings against those of the run in ``config.run_dir``: (the changes that
    define what the run learns, the rest). Both empty for a new run (no state, or no ``config.json``)."""
    saved_file = config.run_dir / CONFIG_FILE
    if not saved_file.is_file() or not any((config.run_dir / name).exists() for name in STATE_FILES):
        return [], []
    saved: dict[str, Any] = json.loads(saved_file.read_text())
    now = as_json(config)
    true_run = config.reward is RewardSource.TRUE and saved.get("reward") == RewardSource.TRUE.value
    defining: list[SettingChange] = []
    free: list[SettingChange] = []
    for name, value in now.items():
        recorded = name in saved
        known = recorded or name in BEFORE_THE_SETTING  # what the run did is known, recorded or not
        ran = saved[name] if recorded else BEFORE_THE_SETTING.get(name)
        if known and ran == value:
            continue
        change = SettingChange(name, ran, value, recorded=recorded)
        moot = name in ONLY_WITH and not saved.get(ONLY_WITH[name]) and not now.get(ONLY_WITH[name])
        free_here = name in FREE_TO_CHANGE or moot or (true_run and name not in AGENT_SETTINGS)
        (free if free_here or not known else defining).append(change)
    return defining, free


def check_resume(config: LearnerConfig) -> list[SettingChange]:
    """Refuse (``ChangedSettingsError``) a resume that would change what the run learns, unless the
    config accepts it; return every change (to record once the run's step count is known).

    A setting the run's ``config.json`` lacks is not refused where the run predates it and the setting's default
    keeps the old behaviour, but it is listed; where the default does otherwise (``BEFORE_THE_SETTING``) the run's
    behaviour then is compared, as if recorded."""
    defining, free = changed_settings(config)
    if defining and not config.accept_changed_settings:
        raise ChangedSettingsError(config.run_dir, defining)
    return [*defining, *free]


def record_resume(run_dir: Path, timesteps: int, changes: list[SettingChange]) -> None:
    """Append the changes of a resume at ``timesteps`` to the run's ``resumes.jsonl``."""
    if not changes:
        return
    line = {
        "at_timesteps": timesteps,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "changes": {c.name: {"run": c.run, "now": c.now, "recorded": c.recorded} for c in changes},
    }
    with (run_dir / RESUMES_FILE).open("a") as out:
        out.write(json.dumps(line, sort_keys=True) + "\n")


def _show(value: Any) -> str:
    if isinstance(value, list):
        return ",".join(map(str, value)) or "(none)"
    if isinstance(value, dict):
        return ",".join(f"{k}={v}" for k, v in value.items()) or "(none)"
    return str(value)
