"""Reading Rerun files back in tests, with rerun's own API."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from pathlib import Path

import rerun as rr


def read_entities(path: Path) -> dict[str, list]:
    """Record batches per entity path, in file order."""
    chunks = rr.chunk.RrdReader(str(path)).stream().to_chunks()
    out: dict[str, list] = {}
    for c in chunks:
        out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def read_stream(path: Path) -> dict[str, list]:
    """`read_entities` of a saved log stream (`rerun --save`), which has no footer."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return read_entities(path)


def wait_entities(path: Path, done: Callable[[dict[str, list]], bool],
                  timeout: float = 10.0) -> dict[str, list]:
    """Re-read a stream that another process is still writing until `done(entities)`."""
    deadline = time.monotonic() + timeout
    last: object = "no file"
    while time.monotonic() < deadline:
        if path.exists():
            try:
                ent = read_stream(path)
            except Exception as e:  # a message half written: read again
                last = e
            else:
                if done(ent):
                    return ent
                last = sorted(ent)
        time.sleep(0.05)
    raise TimeoutError(f"{path} incomplete after {timeout} s: {last}")


def column(batches: list, name: str) -> list:
    """Values of column `name` over the batches that have it (static style chunks do not)."""
    return [v for b in batches if name in b.schema.names
            for v in b.column(b.schema.names.index(name)).to_pylist()]
