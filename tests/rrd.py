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


CONTAINER_KINDS = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}


def read_layouts(path: Path) -> list[dict]:
    """The viewport of each blueprint in a saved file, in the order sent, as a tree: a container
    is {"kind": "horizontal" | "vertical" | ..., "shares": column or row shares or None,
    "children": [...]}, a view {"class": "3D" | "TimeSeries" | ..., "name", "origin",
    "contents": [entity path expressions]}."""
    reader = rr.chunk.RrdReader(str(path))
    layouts = []  # (log time of the viewport, its tree)
    for store in reader.blueprints():
        fields: dict[str, dict[str, object]] = {}
        for c in reader.store(store=store).stream().to_chunks():
            b = c.to_record_batch()
            for i, name in enumerate(b.schema.names):
                if ":" in name:  # an archetype's component; keep the last value logged
                    fields.setdefault(c.entity_path, {})[name.split(":")[1]] = b.column(i).to_pylist()[-1]
            if c.entity_path == "/viewport":
                sent = b.column(b.schema.names.index("log_time")).cast("int64").to_pylist()[-1]
        root = bytes(fields["/viewport"]["root_container"][0]).hex()
        uuid = f"{root[:8]}-{root[8:12]}-{root[12:16]}-{root[16:20]}-{root[20:]}"
        layouts.append((sent, _layout_node(fields, f"container/{uuid}")))
    return [tree for _, tree in sorted(layouts, key=lambda x: x[0])]


def _layout_node(fields: dict[str, dict], ref: str) -> dict:
    """The container or view `ref` of a blueprint's `fields` (see `read_layouts`)."""
    f = fields[f"/{ref}"]
    if ref.startswith("container/"):
        return {"kind": CONTAINER_KINDS[f["container_kind"][0]],
                "shares": f.get("col_shares") or f.get("row_shares"),
                "children": [_layout_node(fields, r) for r in f.get("contents") or []]}
    return {"class": f["class_identifier"][0], "name": (f.get("display_name") or [None])[0],
            "origin": (f.get("space_origin") or [None])[0],
            "contents": fields.get(f"/{ref}/ViewContents", {}).get("query")}
