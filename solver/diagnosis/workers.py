"""Independent pieces of the diagnosis side by side, in forked worker processes.

Each piece (a candidate's fit, a full replay) is deterministic and shares nothing with the
others, so running them in workers gives the same numbers as one after another; on a
2-core machine two workers nearly halve a round of the search.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

#: environment variable: how many worker processes run the pieces (default 2, for a 2-core
#: machine, at most the CPUs; 1 runs them one after another in this process)
WORKERS_VARIABLE = "HRM_DIAGNOSE_WORKERS"


def workers() -> int:
    """Worker processes: `WORKERS_VARIABLE`, default 2, at most the CPUs."""
    value = os.environ.get(WORKERS_VARIABLE, "").strip()
    try:
        wanted = int(value) if value else 2
    except ValueError:
        raise ValueError(f"{WORKERS_VARIABLE} must be a whole number, got {value!r}") from None
    return max(1, min(wanted, os.cpu_count() or 1))


def _counted(fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[Any, int]:
    """fn(*args, **kwargs, progress=...) in a worker, and the progress it reported."""
    done = [0]

    def count(k: int) -> None:
        done[0] += k

    return fn(*args, **kwargs, progress=count), done[0]


def run_all(
    fn: Callable[..., Any], calls: Sequence[tuple[tuple[Any, ...], dict[str, Any]]],
    progress: Callable[[int], None] | None = None,
) -> list[Any]:
    """[fn(*args, **kwargs, progress=progress) for (args, kwargs) in calls], in workers when
    there are several calls and workers (`fn` reports progress through its `progress`
    argument; a worker's is passed on when it finishes)."""
    n = min(workers(), len(calls))
    if n <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        return [fn(*args, **kwargs, progress=progress) for args, kwargs in calls]
    out = []
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("fork")) as pool:
        for future in [pool.submit(_counted, fn, args, kwargs) for args, kwargs in calls]:
            result, done = future.result()
            if progress is not None:
                progress(done)
            out.append(result)
    return out
