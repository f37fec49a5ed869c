"""Real-time scheduling for the estimator: SCHED_FIFO, locked memory, CPU affinity.

`hrm serve --realtime[=PRIORITY]` puts the estimator thread on the kernel's SCHED_FIFO
policy: no ordinary (SCHED_OTHER) task can preempt it, so a busy computer no longer
costs estimates or a multi-millisecond tail.  Zenoh's runtime threads, which carry its
input and output (`rx-N` reads the links, `tx-N` writes them, `net-N`, `app-N` and
`acc-N` run the session's routing, its callbacks and the links' set-up), go to the same
priority, so that a command is read off the socket and routed to the ring, and an
estimate written to it, without waiting behind ordinary tasks either (rx/tx alone were
not enough: docs/benchmarks.md); the service's other Python threads (the health monitor,
the watchdog, the election, the main thread) run one priority below it (`raise_threads`:
the GIL has no priority inheritance); the Rerun logger's process and native library
workers stay at the normal policy.  The process's memory is locked (`mlockall`), so a
page-out never stalls a tick, and `--cpu N` pins the estimator thread to one core (an
isolated one, ideally; docs/service.md).

SCHED_FIFO needs CAP_SYS_NICE or an RLIMIT_RTPRIO (`ulimit -r`) at least the priority;
`mlockall` needs CAP_IPC_LOCK or an RLIMIT_MEMLOCK (`ulimit -l`) above the process's
size.  What was not granted is said in one line, and the service runs as without it.
Every policy is set with SCHED_RESET_ON_FORK, so no child process inherits it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import resource
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: SCHED_FIFO priority of `--realtime` without a value: below the threaded interrupt
#: handlers of a PREEMPT_RT kernel (50), which deliver the packets the estimator waits for
DEFAULT_PRIORITY = 40
#: names of Zenoh's runtime threads (tokio workers): the links' reading and writing, the
#: routing, the callbacks and the acceptor
IO_THREAD = re.compile(r"(rx|tx|app|net|acc)-\d+")
#: under SCHED_FIFO there is no hot poll after an estimate (s): its `sched_yield` yields to
#: threads of its priority only, so a poll would keep ordinary tasks (a normal-priority
#: client, library workers) off the core; a FIFO thread wakes fast from `recv`.
#: Measured: a 200 µs poll cost 1-8 % of the estimates at 1 kHz beside two CPU hogs
#: (docs/benchmarks.md)
FIFO_SPIN = 0.0
#: under SCHED_FIFO, after this long (s) without blocking (a flood that never lets it
#: wait), the estimator sleeps FIFO_REST s: ordinary tasks on its core get 1/21 of it at
#: the least, before the kernel's real-time throttling (a 5 % share per second) would act
FIFO_MAX_RUN = 0.02
FIFO_REST = 0.001

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
_PR_SET_NAME = 15
_libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)


@dataclass(frozen=True)
class RealtimeOptions:
    """What `--realtime[=PRIORITY]` and `--cpu N` ask for."""

    priority: int = DEFAULT_PRIORITY
    cpu: int | None = None  # pin the estimator thread to this CPU
    io: bool = True  # Zenoh's runtime threads at the same priority too

    def __post_init__(self) -> None:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        if not lo <= self.priority <= hi:
            raise ValueError(f"--realtime priority must be between {lo} and {hi}, got {self.priority}")
        if self.cpu is not None and self.cpu not in os.sched_getaffinity(0):
            raise ValueError(f"--cpu {self.cpu}: not one of the CPUs this process may run on "
                             f"{sorted(os.sched_getaffinity(0))}")


@dataclass
class RealtimeState:
    """What was granted, for the status queryable and the start-up line."""

    options: RealtimeOptions
    fifo: bool = False  # the estimator thread runs SCHED_FIFO at options.priority
    memory_locked: bool = False
    cpu: int | None = None  # the CPU the estimator thread is pinned to
    thread_id: int | None = None  # the estimator thread's native id (as `ps -L` shows it)
    io_threads: list[int] = field(default_factory=list)  # Zenoh threads raised to FIFO
    python_threads: list[int] = field(default_factory=list)  # the other Python threads, one below
    problems: list[str] = field(default_factory=list)
    _seen: set[int] = field(default_factory=set, repr=False)  # threads looked at already

    def describe(self) -> dict[str, Any]:
        o = self.options
        return {"requested_priority": o.priority, "requested_cpu": o.cpu,
                "policy": "fifo" if self.fifo else "other",
                "priority": o.priority if self.fifo else 0, "cpu": self.cpu,
                "memory_locked": self.memory_locked, "thread_id": self.thread_id,
                "io_threads": list(self.io_threads), "python_threads": list(self.python_threads),
                "problems": list(self.problems)}

    def summary(self) -> str:
        """The one line `hrm serve` prints about it."""
        o = self.options
        if not self.fifo:
            return (f"hrm serve: --realtime={o.priority} not granted, running at normal priority: "
                    + "; ".join(self.problems) + " (docs/service.md: real-time scheduling)")
        parts = [f"estimator thread {self.thread_id} on SCHED_FIFO {o.priority}"]
        if self.cpu is not None:
            parts.append(f"pinned to CPU {self.cpu}")
        parts.append("memory locked" if self.memory_locked else "memory NOT locked")
        line = "hrm serve: real-time: " + ", ".join(parts)
        return line + ("; " + "; ".join(self.problems) if self.problems else "")


def fifo_denied(priority: int) -> str:
    """Why SCHED_FIFO at `priority` was refused, in the user's terms."""
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    limit = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    return (f"SCHED_FIFO {priority} needs CAP_SYS_NICE or `ulimit -r` >= {priority} "
            f"(now {limit})")


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): every page the process has touched,
    or touches later, stays in RAM (never paged out, so never faulted back in during a
    tick).  ONFAULT: mapped pages are locked as they are first touched rather than all
    faulted in now, which would make the process's resident size ~3x (thread stacks and
    reserved arenas).  None on success, else why not."""
    if _libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        return None
    err = ctypes.get_errno()
    soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // 1024} KiB"
    return (f"memory not locked (mlockall: {os.strerror(err)}; needs CAP_IPC_LOCK or "
            f"`ulimit -l` above the process's size, now {limit})")


def set_fifo(tid: int, priority: int) -> None:
    """Thread `tid` (0: the calling one) on SCHED_FIFO `priority`; PermissionError if denied."""
    os.sched_setscheduler(tid, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))


def name_thread(name: str) -> None:
    """The calling thread's name as the kernel shows it (`ps -L`, `top -H`; 15 bytes)."""
    _libc.prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def enter(options: RealtimeOptions) -> RealtimeState:
    """Make the calling thread real-time as `options` ask; what was granted.

    Nothing here raises: what the kernel refuses goes into `problems`, and the thread runs
    on as it was.  Memory is locked only with FIFO granted (a normal-priority thread
    gains little from it, and a refused --realtime should change nothing).
    """
    state = RealtimeState(options, thread_id=threading.get_native_id())
    name_thread("hrm-estimator")
    try:
        set_fifo(0, options.priority)
        state.fifo = True
    except PermissionError:
        state.problems.append(fifo_denied(options.priority))
    if state.fifo:
        problem = lock_memory()
        state.memory_locked = problem is None
        if problem:
            state.problems.append(problem)
    if options.cpu is not None:
        os.sched_setaffinity(0, {options.cpu})
        state.cpu = options.cpu
    return state


def raise_threads(state: RealtimeState) -> list[int]:
    """Raise this process's threads not yet raised: Zenoh's runtime threads to the
    estimator's FIFO priority, every other thread that runs Python (the health monitor,
    watchdog, election, main thread) to FIFO one below it.  The GIL has no priority
    inheritance: an ordinary thread preempted by a busy machine while it holds the GIL
    would stall the estimator for a scheduler period (tens of ms); one priority below,
    it is preempted by the estimator only.  Zenoh starts its I/O threads with its first
    link, so this is called again as links come up; the thread ids raised now."""
    if not state.fifo:
        return []
    own = {state.thread_id}
    python = {t.native_id for t in threading.enumerate()} - own
    below = max(state.options.priority - 1, 1)
    raised = []
    unnamed = Path("/proc/self/comm").read_text()  # a new thread's name until it sets its own
    for task in Path("/proc/self/task").iterdir():
        tid = int(task.name)
        if tid in state._seen or tid in own:
            continue
        try:
            comm = (task / "comm").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        if state.options.io and IO_THREAD.fullmatch(comm.strip()):
            priority, group = state.options.priority, state.io_threads
        elif tid in python:
            priority, group = below, state.python_threads
        else:  # a native library's workers: left alone, once it has a name
            if comm != unnamed:
                state._seen.add(tid)
            continue
        try:
            set_fifo(tid, priority)
        except OSError:
            continue
        state._seen.add(tid)
        group.append(tid)
        raised.append(tid)
    return raised


def spin_limit(spin: float, fifo: bool) -> float:
    """The hot poll after an estimate (s): `spin`, at most FIFO_SPIN (none) under SCHED_FIFO."""
    return min(spin, FIFO_SPIN) if fifo else spin

