"""The layers of docs/architecture.md, enforced: each package imports only the floors below it.

Parses every module's imports (also those inside functions and under ``TYPE_CHECKING``), so a
product that borrows another's internals, or a floor that reaches up, fails here by file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

_FLOORS: dict[str, set[str]] = {
    "protocol": set(),
    "simulation": {"protocol"},
    "experts": {"simulation", "protocol"},
    "network": {"protocol"},
    "ground_truth": {"experts", "simulation", "protocol"},
    "oracle_server": {"ground_truth", "network", "experts", "simulation", "protocol"},
    "labelling_server": {"ground_truth", "network", "experts", "simulation", "protocol"},
    "learner_client": {"network", "experts", "simulation", "protocol"},
}
ALLOWED: dict[str, set[str]] = {"common": set(), **{p: {*below, "common"} for p, below in _FLOORS.items()}}
"""Project packages each package may import (besides itself); ``common`` (plumbing) is under all."""

FORBIDDEN_THIRD_PARTY: dict[str, set[str]] = {
    "common": {"zenoh", "torch", "gymnasium", "mujoco", "stable_baselines3"},
    "protocol": {"zenoh", "torch", "gymnasium", "mujoco", "stable_baselines3"},
    "network": {"torch", "gymnasium", "mujoco", "stable_baselines3"},
    "simulation": {"zenoh", "torch", "stable_baselines3"},
}
"""Libraries a floor must not need: the wire layer is pure data, the network layer has no simulation."""


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, top-level module) of every import in the file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def violations(package: str) -> list[str]:
    allowed = ALLOWED[package] | {package}
    forbidden = FORBIDDEN_THIRD_PARTY.get(package, set())
    problems = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module in imports_of(path):
            where = f"{path.relative_to(ROOT)}:{line}"
            if module in ALLOWED and module not in allowed:
                problems.append(f"{where} imports {module}")
            if module in forbidden:
                problems.append(f"{where} imports {module}, which {package} must not need")
    return problems


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_the_floors_below_it(package: str) -> None:
    assert (ROOT / package / "__init__.py").is_file(), f"{package} is a package"
    assert violations(package) == []


def test_every_package_of_the_distribution_has_its_layer() -> None:
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} - {"tests", "bench"}
    assert packages == set(ALLOWED), "a new top-level package needs its row here and in docs/architecture.md"


def test_the_check_sees_a_violation(tmp_path: Path) -> None:
    module = tmp_path / "probe.py"
    module.write_text("import os\nfrom oracle_server.oracle import Oracle\n\ndef f():\n    import zenoh.ext\n")
    assert imports_of(module) == [(1, "os"), (2, "oracle_server"), (5, "zenoh")]


LEARNER_PARTS: dict[str, set[str]] = {
    "reward": {"reward", "config", "segments"},
    "feedback": {"feedback", "reward", "config", "segments", "messages"},
    "agent": {"agent", "reward", "config", "segments", "messages", "feedback.process"},
    "dataset": {"dataset", "config", "feedback.records", "feedback.answer_labels"},
}
"""Inside the learner: the agent's process and the feedback process share only the reward models,
the configuration, the recorded segments and the messages; the agent holds the feedback process's
handle (``feedback.process.FeedbackSide``), never its parts. The export (``dataset/``) reads a
finished run's query log, never a live process."""


def _learner_imports(part: str) -> list[tuple[str, str]]:
    found = []
    for path in sorted((ROOT / "learner_client" / part).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("learner_client."):
                found.append((f"{path.relative_to(ROOT)}:{node.lineno}", node.module.removeprefix("learner_client.")))
    return found


@pytest.mark.parametrize("part", sorted(LEARNER_PARTS))
def test_the_learner_is_split_at_its_process_boundary(part: str) -> None:
    allowed = LEARNER_PARTS[part]
    wrong = [f"{where} imports learner_client.{module}" for where, module in _learner_imports(part)
             if module not in allowed and module.split(".")[0] not in allowed]  # fmt: skip
    assert wrong == []
