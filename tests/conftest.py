"""Shared helpers for the service tests: free ports, the service in a subprocess, Zenoh clients.

Every test uses real Zenoh sessions on 127.0.0.1 with multicast scouting off and a port
of its own; the service runs as `python -m service` in a child process.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from service import schema
from service.config import ZenohOptions

if TYPE_CHECKING:
    import numpy as np

    from clients.sim import RobotPublisher

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(proc: subprocess.Popen, sig: int, timeout: float) -> int:
    """Send `sig` (unless the process has ended), wait up to `timeout` s, kill if it hangs;
    the exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(timeout)



#: the layers of the suite, fastest first: `pytest -m unit` is the inner loop
LAYERS = ("unit", "integration", "system")
#: fixtures that start the service or open Zenoh sessions: a test using one is integration at least
_INTEGRATION_FIXTURES = {"endpoint", "service_factory", "client_factory", "rerun_saver"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test exactly one layer marker: its module's `LAYER`, raised by a layer
    marker on the test itself, to integration by a fixture that starts processes or Zenoh, and
    to system by `slow` (a long run)."""
    unlayered = set()
    for item in items:
        declared = getattr(getattr(item, "module", None), "LAYER", None)
        if declared not in LAYERS:
            unlayered.add(str(item.path))
            continue
        rank = max([LAYERS.index(declared)]
                   + [LAYERS.index(m.name) for m in item.iter_markers() if m.name in LAYERS])
        if _INTEGRATION_FIXTURES & set(getattr(item, "fixturenames", ())):
            rank = max(rank, 1)
        if item.get_closest_marker("slow"):
            rank = 2
        if not item.get_closest_marker(LAYERS[rank]):
            item.add_marker(getattr(pytest.mark, LAYERS[rank]))
    if unlayered:
        raise pytest.UsageError(
            "every test module declares its layer, e.g. LAYER = \"unit\" (one of "
            f"{', '.join(LAYERS)}); missing in: {', '.join(sorted(unlayered))}")


class ServiceProcess:
    """`python -m service` listening on its own loopback port."""

    def __init__(self, endpoint: str | None, robot: str, extra: list[str], log: Path,
                 cwd: Path = ROOT, preexec: Callable[[], None] | None = None) -> None:
        """`endpoint` None: no --listen (the Zenoh options are all in `extra`); `preexec`
        runs in the child before the service starts (e.g. dropping privileges)."""
        self.endpoint, self.robot, self.extra, self.log = endpoint, robot, extra, log
        self.cwd, self.preexec = cwd, preexec
        self.proc: subprocess.Popen | None = None

    def start(self) -> ServiceProcess:
        listen = [] if self.endpoint is None else ["--listen", self.endpoint]
        cmd = [sys.executable, "-m", "service", *listen, "--robot", self.robot, *self.extra]
        self._out = open(self.log, "a")
        # the default capture directory lies under the test's own tmp directory
        env = {**os.environ, "XDG_STATE_HOME": str(self.log.parent / "state")}
        self.proc = subprocess.Popen(cmd, cwd=self.cwd, stdout=self._out, stderr=subprocess.STDOUT,
                                     preexec_fn=self.preexec, env=env)
        return self

    def kill(self) -> None:
        """SIGKILL (no clean shutdown: the crash case) and reap."""
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(10.0)
        self._out.close()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, return the exit code (kill if it hangs)."""
        assert self.proc is not None
        rc = stop_process(self.proc, signal.SIGTERM, timeout)
        self._out.close()
        return rc

    def output(self) -> str:
        return self.log.read_text()


class Client:
    """A Zenoh peer connected to the service, collecting shapes and errors in queues."""

    def __init__(self, endpoint: str, robot: str, options: ZenohOptions | None = None) -> None:
        """A peer connected to `endpoint`, or a session of `options` when given."""
        self.keys = schema.Keys(robot)
        self.session = (options or ZenohOptions(mode="peer", connect=(endpoint,))).open()
        self.shapes: queue.Queue = queue.Queue()
        self.errors: queue.Queue = queue.Queue()
        self._subs = [
            self.session.declare_subscriber(
                self.keys.shape, lambda s: self.shapes.put(schema.decode_shape(s.payload.to_bytes()))),
            self.session.declare_subscriber(
                self.keys.errors, lambda s: self.errors.put(schema.decode_map(s.payload.to_bytes()))),
        ]
        self._seq = {"cable_lengths": 0, "tip_force": 0}

    def status(self, timeout: float = 5.0) -> dict[str, Any] | None:
        """The service's status, asking again until `timeout` s (a loaded machine may miss a
        first query's deadline); None if nothing answered."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            for reply in self.session.get(self.keys.status, timeout=max(min(left, 1.0), 0.05)):
                if reply.ok is not None:
                    return schema.decode_map(reply.ok.payload.to_bytes())
            if time.monotonic() >= deadline:
                return None

    def wait_ready(self, timeout: float = 60.0) -> dict[str, Any]:
        """Poll the status queryable until the service answers (a loaded 2-core machine can
        take tens of seconds to import and start it)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.status(timeout=0.5)
            if st is not None:
                return st
            time.sleep(0.1)
        raise TimeoutError("service did not answer its status queryable")

    def alive(self) -> bool:
        replies = list(self.session.liveliness().get(self.keys.alive, timeout=1.0))
        return any(r.ok is not None for r in replies)

    def put_raw(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def send_lengths(self, lengths: Any, seq: int | None = None, **extra: Any) -> int:
        seq = self._next("cable_lengths", seq)
        self.put_raw(self.keys.cable_lengths, schema.encode_cable_lengths(
            time.time(), seq, lengths, extra.get("tensions")))
        return seq

    def send_force(self, force: Any, seq: int | None = None, frame: str = "base") -> int:
        seq = self._next("tip_force", seq)
        self.put_raw(self.keys.tip_force, schema.encode_tip_force(time.time(), seq, force, frame))
        return seq

    def _next(self, name: str, seq: int | None) -> int:
        if seq is None:
            seq = self._seq[name]
        self._seq[name] = seq + 1
        return seq

    def next_shape(self, timeout: float = 5.0) -> dict[str, Any]:
        return self.shapes.get(timeout=timeout)

    def next_error(self, timeout: float = 5.0) -> dict[str, Any]:
        return self.errors.get(timeout=timeout)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def service_factory(endpoint: str, tmp_path: Path) -> Iterator[Any]:
    """Start services (`factory(*extra_args)`), all stopped at teardown."""
    started: list[ServiceProcess] = []

    def factory(*extra: str, robot: str = "test", listen: bool = True,
                cwd: Path = ROOT, preexec: Callable[[], None] | None = None) -> ServiceProcess:
        """`listen=False`: no --listen on the fixture's endpoint (pass --connect etc. in extra)."""
        log = tmp_path / f"service{len(started)}.log"
        svc = ServiceProcess(endpoint if listen else None, robot, list(extra), log, cwd,
                             preexec).start()
        started.append(svc)
        return svc

    yield factory
    for svc in started:
        if svc.proc is not None and svc.proc.poll() is None:
            svc.stop()


@pytest.fixture
def client_factory(endpoint: str) -> Iterator[Any]:
    clients: list[Client] = []

    def factory(robot: str = "test") -> Client:
        c = Client(endpoint, robot)
        clients.append(c)
        return c

    yield factory
    for c in clients:
        c.close()


def publish_paired(pub: RobotPublisher, L: np.ndarray, tip: np.ndarray, count: int) -> None:
    """`count` cable commands L at about 50 Hz, each with the tip `tip` measured at its time
    stamp (no markers): inputs with paired measurements, so that a capture has rows."""
    for _ in range(count):
        t = time.time()
        pub.lengths(L, t=t)
        pub.markers(tip, None, t=t)
        time.sleep(0.02)


def wait_port(port: int, timeout: float = 10.0) -> None:
    """Until something accepts TCP connections on 127.0.0.1:`port`."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on 127.0.0.1:{port}") from None
            time.sleep(0.02)


def rerun_exe() -> Path:
    """The `rerun` binary of rerun-sdk itself (not the .venv/bin wrapper, which would keep
    signals from reaching it)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


class RerunSaver:
    """The `rerun` CLI, headless, streaming every log message it receives to an .rrd file.

    Without `url` it is a gRPC server on 127.0.0.1:`port` that SDKs connect to; with `url`
    it also pulls from that gRPC server (its own server still listens on `port`, so that it
    never takes rerun's default 9876).
    """

    def __init__(self, out: Path, port: int, log: Path, url: str | None = None) -> None:
        self.out, self.port, self.log, self.url = out, port, log, url
        self.proc: subprocess.Popen | None = None

    def start(self) -> RerunSaver:
        cmd = [str(rerun_exe()), "--bind", "127.0.0.1", "--port", str(self.port),
               "--save", str(self.out), *([self.url] if self.url else [])]
        self._out = open(self.log, "a")
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT)
        try:
            wait_port(self.port)
        except TimeoutError:
            self.stop()
            raise
        return self

    def stop(self, timeout: float = 5.0) -> int:
        """SIGINT (its Ctrl-C), wait, kill if it hangs; the exit code."""
        assert self.proc is not None
        rc = stop_process(self.proc, signal.SIGINT, timeout)
        self._out.close()
        return rc


@pytest.fixture
def rerun_saver(tmp_path: Path) -> Iterator[Any]:
    """Start `rerun --save` processes (`factory(name, url=None)` -> RerunSaver on a free port,
    listening once returned), all stopped at teardown."""
    started: list[RerunSaver] = []

    def factory(name: str, url: str | None = None) -> RerunSaver:
        saver = RerunSaver(tmp_path / f"{name}.rrd", free_port(), tmp_path / f"{name}.log", url)
        started.append(saver)
        return saver.start()

    yield factory
    for saver in started:
        if saver.proc is not None and saver.proc.poll() is None:
            saver.stop()
