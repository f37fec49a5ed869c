"""`hrm serve --realtime`: SCHED_FIFO where the machine grants it, a clear line and a normal run
where it does not.  No test needs real-time privilege to pass: the privileged ones are skipped,
with the reason, where the kernel refuses SCHED_FIFO."""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service import realtime
from service.serve import add_arguments, config_from_args
from solver.cables import cable_lengths
from solver.kinematics import kinematic_angles
from solver.params import RobotParams

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

P = RobotParams()
CAP_IPC_LOCK, CAP_SYS_NICE, PR_CAPBSET_DROP = 14, 23, 24


def command(bx_deg: float) -> list[float]:
    return cable_lengths(P, kinematic_angles(P, math.radians(bx_deg), 0.0)).tolist()


def fifo_granted() -> bool:
    """Whether a child process of this one may take SCHED_FIFO."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def without_realtime_privilege() -> None:
    """In the child before exec: no CAP_SYS_NICE / CAP_IPC_LOCK after exec (dropped from the
    bounding set, which is what root's capabilities come from), RLIMIT_RTPRIO 0 and a small
    RLIMIT_MEMLOCK: what an ordinary user gets."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (CAP_SYS_NICE, CAP_IPC_LOCK):
        if libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0) != 0 and os.geteuid() == 0:
            raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 * 1024, 64 * 1024))


def policy(tid: int) -> int:
    """The scheduling policy of thread `tid`, without the reset-on-fork flag."""
    return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK


def thread_cpu_seconds(pid: int, tid: int) -> float:
    """User + system CPU time of thread `tid` of process `pid` (s)."""
    fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def estimates_flow(c, n: int = 20) -> dict:
    """Send `n` commands one after another and return the last estimate."""
    for k in range(n):
        seq = c.send_lengths(command(2.0 * k))
        shape = c.next_shape()
        assert shape["input_seq"]["cable_lengths"] == seq and shape["status"] == "ok"
    return shape


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_realtime_options_are_checked() -> None:
    assert parse("--realtime").realtime == realtime.DEFAULT_PRIORITY
    assert parse("--realtime=12").realtime == 12 and parse().realtime is None
    cfg = config_from_args(parse("--realtime=12", "--cpu", str(min(os.sched_getaffinity(0)))))
    assert cfg.realtime is not None and cfg.realtime.priority == 12
    with pytest.raises(ValueError, match="between 1 and 99"):
        config_from_args(parse("--realtime=0"))
    with pytest.raises(ValueError, match="not one of the CPUs"):
        config_from_args(parse("--realtime", "--cpu", str(os.cpu_count() + 7)))
    with pytest.raises(ValueError, match="--cpu goes with --realtime"):
        config_from_args(parse("--cpu", "0"))


def test_the_hot_poll_is_bounded_under_fifo_only() -> None:
    assert realtime.spin_limit(0.002, fifo=False) == 0.002
    assert realtime.spin_limit(0.002, fifo=True) == realtime.FIFO_SPIN < 1e-4
    assert realtime.spin_limit(0.0, fifo=True) == 0.0
    assert realtime.FIFO_REST / (realtime.FIFO_MAX_RUN + realtime.FIFO_REST) > 0.04


def test_without_the_privilege_it_says_so_in_one_line_and_runs_as_before(
    service_factory, client_factory
) -> None:
    svc = service_factory("--realtime=30", preexec=without_realtime_privilege)
    c = client_factory()
    c.wait_ready(60.0)  # a loaded machine takes long to import the service
    shape = estimates_flow(c)
    assert shape["moment_residual"] < 1e-6
    st = c.status()
    rt = st["realtime"]
    assert rt["policy"] == "other" and rt["priority"] == 0 and not rt["memory_locked"]
    assert policy(rt["thread_id"]) == os.SCHED_OTHER  # honestly refused, not just reported
    assert rt["io_threads"] == []
    assert st["counters"]["estimated"] == 20 and st["counters"]["rejected"] == 0
    lines = [ln for ln in svc.output().splitlines() if "--realtime" in ln]
    assert len(lines) == 1
    assert "not granted" in lines[0] and "CAP_SYS_NICE" in lines[0] and "ulimit -r" in lines[0]
    assert "ready" in svc.output()


@pytest.mark.skipif(not fifo_granted(), reason="this machine refuses SCHED_FIFO to this user "
                    "(no CAP_SYS_NICE, RLIMIT_RTPRIO 0): the granted case cannot be checked here")
def test_granted_the_estimator_thread_runs_fifo_pinned_and_the_rest_below(
    service_factory, client_factory
) -> None:
    cpu = max(os.sched_getaffinity(0))
    svc = service_factory("--realtime=21", "--cpu", str(cpu))
    c = client_factory()
    c.wait_ready(60.0)  # a loaded machine takes long to import the service
    estimates_flow(c)
    time.sleep(3 * 0.1)  # the watchdog raises I/O threads that came up with the link
    rt = c.status()["realtime"]
    pid, tid = svc.proc.pid, rt["thread_id"]
    assert rt["policy"] == "fifo" and rt["priority"] == 21 and rt["cpu"] == cpu
    assert policy(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == 21
    assert os.sched_getaffinity(tid) == {cpu}
    assert Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip() == "hrm-estimator"
    assert rt["io_threads"], "no Zenoh runtime thread was raised"
    for io in rt["io_threads"]:
        assert realtime.IO_THREAD.fullmatch(Path(f"/proc/{pid}/task/{io}/comm").read_text().strip())
        assert policy(io) == os.SCHED_FIFO and os.sched_getparam(io).sched_priority == 21
    # the other Python threads (main, watchdog, health monitor, election) one below: never
    # preempted by ordinary tasks while they hold the GIL, never ahead of the estimator
    assert len(rt["python_threads"]) >= 4
    for t in rt["python_threads"]:
        assert policy(t) == os.SCHED_FIFO and os.sched_getparam(t).sched_priority == 20
    raised = {tid, *rt["io_threads"], *rt["python_threads"]}
    others = [int(t) for t in os.listdir(f"/proc/{pid}/task") if int(t) not in raised]
    assert len(others) >= 2  # native library workers (numba, OpenBLAS)
    assert all(policy(t) == os.SCHED_OTHER for t in others)
    if rt["memory_locked"]:
        vmlck = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
                     if ln.startswith("VmLck:"))
        assert int(vmlck.split()[1]) > 0
    assert "real-time: estimator thread" in svc.output()


@pytest.mark.skipif(not fifo_granted(), reason="this machine refuses SCHED_FIFO to this user "
                    "(no CAP_SYS_NICE, RLIMIT_RTPRIO 0): the FIFO hot wait cannot run here")
def test_under_fifo_the_hot_wait_blocks_between_commands(service_factory, client_factory) -> None:
    """At 100 Hz with --spin 5 ms a poll that ran its full length would take half a core; under
    FIFO there is no poll and the thread blocks, so it takes a small share."""
    svc = service_factory("--realtime=21", "--spin", "0.005")
    c = client_factory()
    c.wait_ready(60.0)  # a loaded machine takes long to import the service
    estimates_flow(c, 5)
    tid = c.status()["realtime"]["thread_id"]
    before, t0 = thread_cpu_seconds(svc.proc.pid, tid), time.monotonic()
    for k in range(300):
        c.send_lengths(command(k % 60))
        time.sleep(0.01)
    share = (thread_cpu_seconds(svc.proc.pid, tid) - before) / (time.monotonic() - t0)
    assert c.status()["counters"]["estimated"] >= 5 + 250
    assert share < 0.25, f"the FIFO estimator thread took {share:.0%} of a core at 100 Hz"
