"""Machines made of Linux network namespaces, for deployment tests and benchmarks.

A ``Lab`` is a hub namespace (where the router runs) and one namespace per "machine", each joined
to the hub by its own veth pair on 198.18.<i>.0/24 (RFC 2544's range for network tests): the
machine is 198.18.<i>.1, the hub's side of its link 198.18.<i>.254. Traffic only ever flows between
these namespaces; nothing is routed to the host or beyond. ``kill`` takes a machine off the network
at once (every process in it SIGKILLed, its namespace and link removed), as a power cut would.
``close`` removes everything the lab made.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

from network import processes

SUBNET = "198.18"
"""The first two octets of every address (198.18.0.0/15 is reserved for network tests)."""


def unavailable() -> str | None:
    """Why a lab cannot be made here (not root, no ``ip``), or None."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def _pids_in(namespace: str) -> list[int]:
    done = subprocess.run(["ip", "netns", "pids", namespace], capture_output=True, text=True)
    return [int(pid) for pid in done.stdout.split()]


class Lab:
    """A hub namespace and ``machines`` joined to it (see the module's docstring).

    Args:
        machines: names of the machines (short: they name interfaces, at most 15 characters with
            the lab's prefix).
        prefix: names this lab's namespaces and links apart from other labs (default from the pid).
    """

    def __init__(self, machines: Sequence[str], prefix: str | None = None) -> None:
        self.prefix = prefix or f"r{os.getpid() % 100000}"
        self.hub = f"{self.prefix}-hub"
        self.machines = {name: i + 1 for i, name in enumerate(machines)}
        self._made: list[str] = []
        self._processes: list[subprocess.Popen[bytes]] = []
        try:
            self._make()
        except BaseException:
            self.close()
            raise

    def _namespace(self, machine: str) -> str:
        return self.hub if machine == "hub" else f"{self.prefix}-{machine}"

    def _make(self) -> None:
        _ip("netns", "add", self.hub)
        self._made.append(self.hub)
        _ip("-n", self.hub, "link", "set", "lo", "up")
        for name, i in self.machines.items():
            namespace, link = self._namespace(name), f"{self.prefix}v{i}"
            _ip("netns", "add", namespace)
            self._made.append(namespace)
            _ip("link", "add", link, "type", "veth", "peer", "name", f"{link}h")
            _ip("link", "set", link, "netns", namespace)
            _ip("link", "set", f"{link}h", "netns", self.hub)
            _ip("-n", namespace, "addr", "add", f"{self.address(name)}/24", "dev", link)
            _ip("-n", self.hub, "addr", "add", f"{self.hub_address(name)}/24", "dev", f"{link}h")
            for ns, dev in ((namespace, link), (namespace, "lo"), (self.hub, f"{link}h")):
                _ip("-n", ns, "link", "set", dev, "up")

    def address(self, machine: str) -> str:
        """The machine's own address."""
        return f"{SUBNET}.{self.machines[machine]}.1"

    def hub_address(self, machine: str) -> str:
        """The hub's address on the machine's link (where the machine reaches the router)."""
        return f"{SUBNET}.{self.machines[machine]}.254"

    def command(self, machine: str, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside ``machine`` (``hub`` for the hub)."""
        return ["ip", "netns", "exec", self._namespace(machine), *argv]

    def spawn(self, machine: str, argv: Sequence[str], log_path: Path) -> subprocess.Popen[bytes]:
        """Start ``argv`` in ``machine``, in its own process group (``network.processes.spawn``:
        it dies with this process); ``ip netns exec`` execs it, so the pid is the command's."""
        process = processes.spawn(self.command(machine, argv), log_path=log_path)
        self._processes.append(process)
        return process

    def run(self, machine: str, argv: Sequence[str], timeout: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(self.command(machine, argv), capture_output=True, text=True, timeout=timeout)

    def pids(self, machine: str) -> list[int]:
        return _pids_in(self._namespace(machine))

    def kill(self, machine: str) -> None:
        """Cut ``machine`` off: SIGKILL every process in it, then remove its namespace and link."""
        namespace = self._namespace(machine)
        for pid in self.pids(machine):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while self.pids(machine) and time.monotonic() < deadline:
            time.sleep(0.05)
        if namespace in self._made:
            _ip("netns", "delete", namespace)  # its veth end goes with it, and so does the hub's
            self._made.remove(namespace)

    def close(self) -> None:
        """Stop what the lab started (SIGTERM, then SIGKILL) and remove every namespace it made."""
        for process in self._processes:
            if process.poll() is None:
                with contextlib.suppress(processes.ServerDidNotStop):
                    processes.stop(process, 10)
        for namespace in reversed(self._made):
            for pid in _pids_in(namespace):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            with contextlib.suppress(OSError):
                _ip("netns", "delete", namespace)
        self._made.clear()

    def __enter__(self) -> Lab:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()
