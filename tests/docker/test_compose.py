"""The image and the compose files of ``docker/``, built and run here with no image registry.

The project image is built from ``docker/Dockerfile`` on a base made with ``debootstrap`` (Debian
bookworm's Python 3.11 and EGL libraries, ``docker import``-ed), pip installing from a wheelhouse of
the project's dependencies that this machine's own pip configuration makes and that a loopback HTTP
server hands to the build. ``docker/compose.yaml`` then runs with ``docker/compose.hostnet.yaml``:
every container on the host's network, every link on 127.0.0.1, no container network at all: a
router, an oracle and a learner whose every item must be answered, with the labelling server beside
them; then the same through ``compose.tls.yaml`` (mutual TLS, access control).

Slow to make, so kept between runs (both keyed by what they are made from; older keys are removed):
the base image ``multi-feedback-rlhf-test-base:<key>`` (~380 MB in docker's store) and the wheelhouse
in ``$RLHF_DOCKER_TEST_CACHE`` (default ``~/.cache/multi-feedback-rlhf/docker-test``, ~450 MB).
Everything else the test makes (the project image, containers, volumes, a dockerd it started) goes.

It skips only where docker cannot run (no docker CLI or compose, no daemon and none to start, or no
root for debootstrap); with ``RLHF_REQUIRE_DOCKER=1`` (``.ci/run``) that fails instead.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import http.server
import io
import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import tomllib
import urllib.request
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import json5
import pytest

from network.zenoh_config import free_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(3600)]

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
REQUIRE_ENV = "RLHF_REQUIRE_DOCKER"
"""Set to 1 where the test must run (CI): what would skip it fails it."""
CACHE_DIR = Path(os.environ.get("RLHF_DOCKER_TEST_CACHE") or Path.home() / ".cache/multi-feedback-rlhf/docker-test")

BASE_SUITE, BASE_MIRROR = "bookworm", "http://deb.debian.org/debian"
BASE_PACKAGES = ("python3", "python3-venv", "libegl1", "libopengl0", "libegl-mesa0", "libgl1-mesa-dri")
"""Python 3.11 and what the Dockerfile's APT_PACKAGES would install (the build then installs none)."""
BASE_REPOSITORY = "multi-feedback-rlhf-test-base"

ORACLE_OPTIONS = "--clusters 50 --calibration-steps 500 --calibration-segments 20 --workers 1"
"""Calibration small enough to be ready in seconds (tests/support/servers.py's SMALL_SERVER)."""


def learner_options(timesteps: int, budget: int) -> str:
    """A small run asking ratings and comparisons (tests/support/learners.py's SMALL_LEARNER)."""
    return (
        f"--timesteps {timesteps} --budget {budget} --types rating,comparison --n-envs 2 --segment-length 20 "
        "--items-per-query 4 --reward-hidden 32,32 --reward-round-seconds 2 --query-timeout 30"
    )


Row = tuple[str, str, str | None]
"""A learner's query: its feedback type, status and answerer."""
BUILD_TIMEOUT_S, UP_TIMEOUT_S, RUN_TIMEOUT_S = 1800, 600, 900


def unavailable(reason: str) -> None:
    """Skip the test for ``reason``, or fail it where docker is required."""
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{reason} (and {REQUIRE_ENV}=1)")
    pytest.skip(reason)


def run(
    command: Sequence[str], *, timeout: float = 120, env: dict[str, str] | None = None, check: bool = True
) -> subprocess.CompletedProcess[bytes]:
    """``command``, its output captured; on failure an ``AssertionError`` with the output's end."""
    result = subprocess.run(list(command), capture_output=True, timeout=timeout, env=env)
    if check and result.returncode != 0:
        output = (result.stdout + result.stderr).decode(errors="replace")[-4000:]
        raise AssertionError(f"{' '.join(command)} exited with {result.returncode}:\n{output}")
    return result


def key_of(*parts: object) -> str:
    return hashlib.sha256(json.dumps([str(p) for p in parts]).encode()).hexdigest()[:12]


# -- docker itself --------------------------------------------------------------------------------


def daemon_answers() -> bool:
    return run(["docker", "info"], timeout=30, check=False).returncode == 0


@contextlib.contextmanager
def docker_daemon(workdir: Path) -> Iterator[None]:
    """The docker daemon: the one running, or one started here (as root) and stopped at the end.

    One started here makes no bridge network and touches no firewall rules: the tests use the
    host's network only.
    """
    if shutil.which("docker") is None:
        unavailable("no docker CLI (apt-get install docker.io)")
    if daemon_answers():
        yield
        return
    if shutil.which("dockerd") is None or os.geteuid() != 0:
        unavailable("no docker daemon answers, and none can be started here (dockerd as root)")
    log = (workdir / "dockerd.log").open("wb")
    daemon = subprocess.Popen(["dockerd", "--bridge=none", "--iptables=false", "--ip-masq=false"],
                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not daemon_answers():
            assert daemon.poll() is None and time.monotonic() < deadline, (workdir / "dockerd.log").read_text()[-3000:]
            time.sleep(0.5)
        yield
    finally:
        stopping = time.monotonic()
        daemon.terminate()
        try:
            daemon.wait(60)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
        log.close()
        print(f"dockerd stopped {time.monotonic() - stopping:.0f} s")


@functools.cache
def compose_command() -> tuple[str, ...]:
    """``docker-compose`` (v1, Debian's) or ``docker compose`` (v2), whichever is here."""
    if shutil.which("docker-compose"):
        return ("docker-compose",)
    if run(["docker", "compose", "version"], check=False).returncode == 0:
        return ("docker", "compose")
    unavailable("no docker compose (apt-get install docker-compose)")
    raise AssertionError("unreachable")


# -- what the build needs: a base image and a wheelhouse ----------------------------------------


def base_image(workdir: Path) -> str:
    """A Debian image with Python 3.11 and EGL, made with debootstrap once per key and kept."""
    tag = f"{BASE_REPOSITORY}:{key_of(BASE_SUITE, BASE_MIRROR, BASE_PACKAGES, 'minbase')}"
    if run(["docker", "image", "inspect", tag], check=False).returncode == 0:
        return tag
    if shutil.which("debootstrap") is None or os.geteuid() != 0:
        unavailable("making the base image needs debootstrap, as root (apt-get install debootstrap)")
    for old in run(["docker", "images", "-q", BASE_REPOSITORY]).stdout.decode().split():
        run(["docker", "rmi", "-f", old], check=False)
    rootfs = workdir / "rootfs"
    try:
        run(["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}", BASE_SUITE, str(rootfs),
             BASE_MIRROR], timeout=1200)  # fmt: skip
        for leftover in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for path in (rootfs / leftover).glob("*"):
                if path.is_file():
                    path.unlink()
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imported = subprocess.run(["docker", "import", "-", tag], stdin=tar.stdout, capture_output=True, timeout=600)
        assert tar.wait() == 0 and imported.returncode == 0, imported.stderr.decode()
    finally:
        shutil.rmtree(rootfs, ignore_errors=True)
    return tag


def wheelhouse() -> Path:
    """Every dependency of the project as a wheel, made by this machine's pip once per key and kept."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    requirements = [*project["project"]["dependencies"], *project["build-system"]["requires"]]
    key = key_of(requirements, sys.version_info[:2], sys.platform, os.uname().machine)
    directory = CACHE_DIR / f"wheelhouse-{key}"
    if directory.is_dir():
        return directory
    CACHE_DIR.mkdir(parents=True, exist_ok=True)
    for old in CACHE_DIR.glob("wheelhouse-*"):
        shutil.rmtree(old, ignore_errors=True)
    partial = Path(tempfile.mkdtemp(prefix="partial-", dir=CACHE_DIR))
    try:
        run([sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(partial), *requirements], timeout=1800)
        partial.rename(directory)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return directory


@contextlib.contextmanager
def served(directory: Path) -> Iterator[str]:
    """``directory`` over HTTP on 127.0.0.1 (pip's --find-links reads its listing): its URL."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, directory=str(directory), **kwargs)  # type: ignore[arg-type]

        def log_message(self, format: str, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


def image_ids() -> set[str]:
    return set(run(["docker", "images", "-aq", "--no-trunc"]).stdout.decode().split())


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The project's image, built here with no registry; removed at the end with what its build left."""
    workdir = tmp_path_factory.mktemp("docker")
    with docker_daemon(workdir):
        compose_command()
        started = time.monotonic()
        base = base_image(workdir)
        wheels = wheelhouse()
        prepared = time.monotonic()
        tag = f"multi-feedback-rlhf-test:{uuid.uuid4().hex[:12]}"
        before = image_ids()
        try:
            with served(wheels) as url:
                log = workdir / "build.log"
                build = run(["docker", "build", "--network", "host", "--file", str(DOCKER / "Dockerfile"),
                             "--build-arg", f"BASE_IMAGE={base}", "--build-arg", "APT_PACKAGES=",
                             "--build-arg", f"WHEELHOUSE_URL={url}", "--tag", tag, str(ROOT)],
                            timeout=BUILD_TIMEOUT_S, check=False)  # fmt: skip
                log.write_bytes(build.stdout + build.stderr)
                assert build.returncode == 0, log.read_text(errors="replace")[-5000:]
            print(f"\nbase image and wheelhouse {prepared - started:.0f} s, build {time.monotonic() - prepared:.0f} s")
            yield tag
        finally:
            removing = time.monotonic()
            run(["docker", "rmi", "-f", tag], check=False)
            for leftover in image_ids() - before:  # a failed build's steps
                run(["docker", "rmi", "-f", leftover], check=False)
            print(f"image removed {time.monotonic() - removing:.0f} s")


# -- a compose project on the host's network ------------------------------------------------------


@dataclass
class Stack:
    """One compose project of ``docker/compose.yaml`` with the host-network override."""

    files: tuple[Path, ...]
    project: str
    env: dict[str, str]

    def compose(self, *args: str, timeout: float = 120, check: bool = True) -> subprocess.CompletedProcess[bytes]:
        files = [arg for path in self.files for arg in ("-f", str(path))]
        command = [*compose_command(), "-p", self.project, *files, "--profile", "labelling", *args]
        return run(command, timeout=timeout, env=self.env, check=check)

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-q", service).stdout.decode().split()
        assert len(ids) == 1, f"{service}: containers {ids}"
        return ids[0]

    def state(self, service: str) -> dict[str, object]:
        state: dict[str, object] = json.loads(run(["docker", "inspect", "-f", "{{json .State}}",
                                                   self.container(service)]).stdout)  # fmt: skip
        return state

    def logs(self) -> str:
        result = self.compose("logs", "--no-color", "--tail", "60", check=False)
        return (result.stdout + result.stderr).decode(errors="replace")[-12000:]

    def wait_exited(self, service: str, timeout: float) -> dict[str, object]:
        deadline = time.monotonic() + timeout
        while (state := self.state(service))["Status"] != "exited":
            assert time.monotonic() < deadline, f"{service} {state['Status']} after {timeout:.0f} s:\n{self.logs()}"
            time.sleep(2)
        return state

    def copy_out(self, service: str, path: str, into: Path) -> Path:
        """``path`` of the service's container (its volumes included), as a directory under ``into``."""
        archive = run(["docker", "cp", f"{self.container(service)}:{path}", "-"], timeout=120).stdout
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(into, filter="data")
        return into / Path(path).name


@contextlib.contextmanager
def stack(image: str, workdir: Path, learner: str, *, certs: Path | None = None) -> Iterator[Stack]:
    """A compose project of ``compose.yaml`` (and ``compose.tls.yaml`` with ``certs``) and the
    host-network override, its router on a free loopback port, its learners' options ``learner``;
    ``down -v`` at the end, which must leave no container and no volume."""
    port = free_port()
    client: dict[str, object]
    if certs is None:
        endpoint, client = f"tcp/127.0.0.1:{port}", {"mode": "client"}
    else:  # the documented client file, pointed at the loopback port
        endpoint, client = f"tls/127.0.0.1:{port}", json5.loads((DOCKER / "zenoh" / "client-mtls.json5").read_text())
    client |= {"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}}
    client_file = workdir / "client.json5"
    client_file.write_text(json.dumps(client))
    client_file.chmod(0o644)
    overlays = ("compose.tls.yaml",) if certs is not None else ()
    files = (DOCKER / "compose.yaml", *(DOCKER / name for name in overlays), DOCKER / "compose.hostnet.yaml")
    project = f"rlhftest{uuid.uuid4().hex[:8]}"
    settings = {"RLHF_IMAGE": image, "HOSTNET_ROUTER_LISTEN": endpoint, "HOSTNET_ZENOH_CONFIG": str(client_file),
                "HEALTHCHECK_INTERVAL": "3s", "ORACLE_OPTIONS": ORACLE_OPTIONS, "LEARNER_OPTIONS": learner,
                "LABELLING_OPTIONS": f"{ORACLE_OPTIONS} --host 127.0.0.1 --port {free_port()}",
                **({"CERTS": str(certs)} if certs is not None else {})}  # fmt: skip
    project_stack = Stack(files, project, {**os.environ, **settings})
    try:
        yield project_stack
    finally:
        stopping = time.monotonic()
        project_stack.compose("down", "--volumes", "--timeout", "30", timeout=180, check=False)
        print(f"compose down {time.monotonic() - stopping:.0f} s")
        left = run(["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"]).stdout.split()
        volumes = run(["docker", "volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={project}"])
        assert not left and not volumes.stdout.split(), f"compose down left containers {left} or volumes"


def up(project_stack: Stack, *services: str) -> None:
    """``up -d``: compose starts the learner only once the oracle's healthcheck says healthy."""
    started = time.monotonic()
    result = project_stack.compose("up", "-d", *services, timeout=UP_TIMEOUT_S, check=False)
    output = (result.stdout + result.stderr).decode(errors="replace")
    assert result.returncode == 0, f"compose up failed:\n{output[-3000:]}\n{project_stack.logs()}"
    print(f"compose up {' '.join(services)} {time.monotonic() - started:.0f} s")


def wait_healthy(project_stack: Stack, service: str, timeout: float) -> bool:
    """Whether the service's healthcheck says healthy within ``timeout`` (it fails if it exits)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = project_stack.state(service)
        assert state["Status"] == "running", f"{service} {state['Status']}:\n{project_stack.logs()}"
        if state["Health"]["Status"] == "healthy":  # type: ignore[index]
            return True
        time.sleep(2)
    return False


def queries(run_dir: Path) -> list[Row]:
    with contextlib.closing(sqlite3.connect(run_dir / "feedback.sqlite")) as db:
        return list(db.execute("SELECT feedback_type, status, answerer FROM queries"))


def finished_learner(project_stack: Stack, workdir: Path) -> tuple[dict[str, object], list[Row]]:
    """Wait for the learner to finish its run; its summary and its queries (from its volume)."""
    started = time.monotonic()
    learner = project_stack.wait_exited("learner", RUN_TIMEOUT_S)
    print(f"learner run {time.monotonic() - started:.0f} s")
    assert learner["ExitCode"] == 0, project_stack.logs()
    runs = project_stack.copy_out("learner", "/data/runs", workdir)
    (run_dir,) = [path.parent for path in runs.glob("*/summary.json")]
    summary: dict[str, object] = json.loads((run_dir / "summary.json").read_text())
    print(f"summary: {summary}")
    assert project_stack.state("oracle-hopper")["Status"] == "running", project_stack.logs()
    return summary, queries(run_dir)


def assert_every_item_answered(summary: dict[str, object], rows: list[Row], budget: int) -> None:
    asked, feedback = summary["asked_items"], summary["feedback"]
    assert isinstance(asked, int) and isinstance(feedback, dict), summary
    # The planner spreads the budget over the run: all of it but the last query's worth is asked by its end.
    assert budget - 4 <= asked <= budget and summary["failed_queries"] == 0, summary
    assert summary.get("unanswered_queries", 0) == 0, summary
    assert sum(feedback.values()) == asked, summary  # a label per rating and per pair
    assert rows and {status for _, status, _ in rows} == {"answered"}, rows
    assert {answerer for *_, answerer in rows} == {"oracle-hopper"}, rows
    assert {feedback_type for feedback_type, *_ in rows} <= {"rating", "comparison"}, rows


def openssl(*args: str) -> None:
    run(["openssl", *args], timeout=60)


def make_certificates(directory: Path) -> Path:
    """The study's CA and, signed by it, the certificates compose.tls.yaml mounts (CN = their names)."""
    directory.mkdir()
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    openssl("req", "-x509", *ec, "-keyout", str(directory / "ca.key"), "-out", str(directory / "ca.pem"),
            "-days", "2", "-subj", "/CN=study-ca")  # fmt: skip
    for name in ("router", "oracle", "labelling", "learner", "asker"):
        key, csr, ext = (directory / f"{name}.{suffix}" for suffix in ("key", "csr", "ext"))
        openssl("req", *ec, "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        ext.write_text("subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
        ca, ca_key = directory / "ca.pem", directory / "ca.key"
        openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
                "-out", str(directory / f"{name}.pem"), "-days", "2", "-extfile", str(ext))  # fmt: skip
        key.chmod(0o644)  # the containers' user (uid 1000) reads them; a real study chowns them instead
    return directory


# -- the tests ------------------------------------------------------------------------------------


def test_the_image_has_every_command_and_renders_offscreen(image: str) -> None:
    scripts = sorted(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])
    check = "for s in " + " ".join(scripts) + '; do command -v "$s" >/dev/null || { echo "missing $s"; exit 1; }; done'
    run(["docker", "run", "--rm", "--network", "host", image, "sh", "-c", check], timeout=120)
    render = (
        "import labelling_server\n"  # sets MUJOCO_GL=egl, as the labelling server runs
        "from simulation.simulators import make_simulator\n"
        "sim = make_simulator('Hopper-v5', render_size=48)\n"
        "sim.reset(seed=0)\n"
        "frame = sim.render()\n"
        "assert frame.shape[:2] == (48, 48) and frame.std() > 0, frame.shape\n"
    )
    run(["docker", "run", "--rm", "--network", "host", image, "python", "-c", render], timeout=300)


def test_compose_router_oracle_and_a_learner_that_gets_every_item_answered(image: str, tmp_path: Path) -> None:
    with stack(image, tmp_path, learner_options(2048, 20)) as project_stack:
        up(project_stack, "router", "oracle-hopper", "learner")
        health = project_stack.state("oracle-hopper")["Health"]
        assert isinstance(health, dict) and health["Status"] == "healthy", health
        # docs/deployment.md's check by hand: oracle-ask in a container, through the router
        asked = run(["docker", "exec", project_stack.container("oracle-hopper"), "oracle-ask", "--env", "Hopper-v5",
                     "--types", "rating,comparison", "--wait", "20"], timeout=180)  # fmt: skip
        answers = dict(re.findall(r"^  (\w+) +[\d.]+ ms  (.*)$", asked.stdout.decode(), re.MULTILINE))
        assert set(answers) == {"rating", "comparison"}, asked.stdout
        assert not [words for words in answers.values() if words.startswith(("no answer", "error"))], asked.stdout
        # the labelling server, as docs/deployment.md starts it: a labeller first, then the service
        add = ["run", "--rm", "--no-deps", "labelling", "labelling-server", "labellers", "add", "alice",
               "--file", "/data/labelling/labellers.toml"]  # fmt: skip
        assert b"invite link" in project_stack.compose(*add, timeout=180).stdout
        up(project_stack, "labelling")
        summary, rows = finished_learner(project_stack, tmp_path)
        assert wait_healthy(project_stack, "labelling", UP_TIMEOUT_S)
        page = project_stack.env["LABELLING_OPTIONS"].rsplit(" ", 1)[1]
        with urllib.request.urlopen(f"http://127.0.0.1:{page}/", timeout=30) as response:
            assert response.status == 200
    assert summary["env_id"] == "Hopper-v5" and summary["timesteps"] == 2048, summary
    assert_every_item_answered(summary, rows, 20)


def test_the_tls_variant_answers_through_mutual_tls_and_access_control(image: str, tmp_path: Path) -> None:
    certs = make_certificates(tmp_path / "certs")
    with stack(image, tmp_path, learner_options(1024, 8), certs=certs) as project_stack:
        up(project_stack, "router", "oracle-hopper", "learner")
        oracle = project_stack.container("oracle-hopper")
        assert project_stack.state("oracle-hopper")["Health"]["Status"] == "healthy"  # type: ignore[index]
        # The same probe with the oracle's own certificate: the router lets an answerer answer, not ask.
        probe = json.loads(run(["docker", "inspect", "-f", "{{json .Config.Healthcheck.Test}}", oracle]).stdout)
        as_oracle = run(["docker", "exec", "-e", "PROBE_CERTIFICATE=", "-e", "PROBE_PRIVATE_KEY=", oracle,
                         *probe[1:]], timeout=60, check=False)  # fmt: skip
        assert as_oracle.returncode == 1, as_oracle
        summary, rows = finished_learner(project_stack, tmp_path)
    assert_every_item_answered(summary, rows, 8)
