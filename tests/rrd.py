"""Reading Rerun files back in tests, with rerun's own API."""

from __future__ import annotations

from pathlib import Path

import rerun as rr


def read_entities(path: Path) -> dict[str, list]:
    chunks = rr.chunk.RrdReader(str(path)).stream().to_chunks()
    out: dict[str, list] = {}
    for c in chunks:
        out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def column(batches: list, name: str) -> list:
    return [v for b in batches for v in b.column(b.schema.names.index(name)).to_pylist()]
