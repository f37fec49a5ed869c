"""`hrm bench latency --load N --realtime --qp structured osqp`: the conditions measured in one
run, side by side, and the load processes it starts (running while asked, gone after).
Nothing here is timed: the figures are the benchmark's to print, not the tests' to judge."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from clients.bench_latency import BUSY_LOOP, CpuLoad
from tests.conftest import free_port
from tests.test_realtime import fifo_granted, thread_cpu_seconds

LAYER = "integration"  # tests/conftest.py: unit, integration (Zenoh, processes) or system

ROOT = Path(__file__).resolve().parents[1]


def cpu_seconds(pid: int) -> float:
    return thread_cpu_seconds(pid, pid)


def test_cpu_load_runs_busy_processes_and_stops_them() -> None:
    with CpuLoad(2, limit=60.0) as load:
        pids = [p.pid for p in load._procs]
        assert len(pids) == 2
        time.sleep(0.5)  # the interpreters start
        before = [cpu_seconds(pid) for pid in pids]
        time.sleep(1.0)
        busy = [cpu_seconds(pid) - b for pid, b in zip(pids, before, strict=True)]
        for pid in pids:
            assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    assert all(b > 0.05 for b in busy), busy  # spinning, not sleeping
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists()


def test_cpu_load_ends_by_itself_after_its_limit() -> None:
    load = CpuLoad(1, limit=1.0).__enter__()
    (proc,) = load._procs
    assert proc.wait(30) == 0  # the loop's own deadline, no signal


def test_bench_latency_measures_every_condition_side_by_side(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    run = subprocess.run(
        [sys.executable, "-m", "clients.cli", "bench", "latency", "--rates", "200",
         "--duration", "0.4", "--pings", "20", "--port", str(free_port()), "--json", str(out),
         "--load", "1", "--realtime=15", "--qp", "structured", "osqp"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    res = json.loads(out.read_text())
    conds = res["conditions"]
    got = [(c["qp"], c["realtime"], c["load"]) for c in conds]
    assert got == [(qp, rt, load) for qp in ("structured", "osqp") for rt in (None, 15)
                   for load in (0, 1)]
    granted = fifo_granted()
    for c in conds:
        (row,) = c["rates"]
        assert row["sent"] == 80 and row["estimated"] + row["dropped"] + row["lost"] == 80
        assert row["estimated"] > 0
        if c["realtime"] is None:
            assert c["granted"] is None and "normal scheduling" in c["label"]
        else:
            assert c["granted"]["policy"] == ("fifo" if granted else "other")
            assert ("SCHED_FIFO 15" if granted else "NOT granted") in c["label"]
    assert "side by side (same invocation)" in run.stdout
    table = run.stdout.split("side by side (same invocation):")[1]
    assert all(c["label"] in table for c in conds)
    assert "p50 vs" in table and "beyond" in table
    assert not leftover_load_processes()


def leftover_load_processes() -> list[int]:
    """Processes still running the benchmark's busy loop."""
    left = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if BUSY_LOOP.encode() in (proc / "cmdline").read_bytes():
                    left.append(int(proc.name))
            except OSError:
                continue
    return left
