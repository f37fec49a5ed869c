"""Recordings in the SPEC §6 CSV format: read and write, validated, as numpy arrays.

Columns: `t` (s, any origin, increasing), `L_0..L_3` (m), `F_x, F_y, F_z` (N, base
frame), `tip_x, tip_y, tip_z` (m, measured), optional `T_0..T_3` (N) and
`m{i}_x, m{i}_y, m{i}_z` for i = 1..n (m).  Measured cells may be empty or `nan` (gaps);
a row with a missing input or a time not after the previous row's is skipped, counted.
Any other column is kept, as floats, in `Recording.extra` (e.g. the `est_*` columns of
`hrm record`).  The writer lives in `service.recording` (the service writes health
captures too) and is re-exported here.
"""

from __future__ import annotations

import csv
import os
import re
import sys
from pathlib import Path

import numpy as np

from service.recording import REQUIRED, TENSIONS, marker_columns, write_recording
from solver.files import open_user_file
from solver.recording import Recording

__all__ = ["REQUIRED", "TENSIONS", "marker_columns", "read_recording", "write_recording"]

_MARKER = re.compile(r"^m(\d+)_([xyz])$")
INPUTS = REQUIRED[:8]
#: most data rows read: a diagnosis replays every row once per model it tries (3,000 rows
#: take ~10 s on a 2-core machine, docs/benchmarks.md), so 500,000 rows (8 min at 1 kHz)
#: are already an hour's work
MAX_ROWS = 500_000
#: bytes a cell may take in a file accepted before reading (a generous bound: %.17g and a comma)
MAX_CELL_BYTES = 32
#: rows parsed into one array at a time (the parser holds at most this many as Python floats)
BLOCK_ROWS = 65_536
#: files from this size on get a progress bar (bytes)
PROGRESS_BYTES = 20_000_000
#: share of the rows with inputs that may be skipped for a time not after the previous row's
TIME_SKIP_LIMIT = 0.5


def _cell(path: str | Path, row: int, column: str, text: str) -> float:
    """One cell as a float: empty or `nan` is missing (nan); anything else unreadable or
    infinite is a ValueError naming the row and the column."""
    text = text.strip()
    if not text:
        return float("nan")
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{path}: data row {row} (line {row + 2}), column {column}: "
                         f"{text!r} is not a number") from None
    if np.isinf(v):
        raise ValueError(f"{path}: data row {row} (line {row + 2}), column {column}: "
                         f"{text!r} is not finite")
    return v


def _too_long() -> str:
    return (f"hrm reads at most {MAX_ROWS:,} rows (a diagnosis replays every row once per "
            "model it tries); cut the recording to the minutes of interest or decimate it")


def _lines(fh, path: str | Path, size: int, progress: bool):
    """The file's lines, with a progress bar (stderr, bytes) for a large file."""
    if not progress or size < PROGRESS_BYTES:
        yield from fh
        return
    from tqdm import tqdm

    with tqdm(total=size, unit="B", unit_scale=True, desc=f"read {Path(path).name}",
              file=sys.stderr, mininterval=0.5) as bar:
        for line in fh:
            bar.update(len(line))
            yield line


def read_recording(path: str | Path, progress: bool = False) -> Recording:
    """Load a SPEC §6 CSV; ValueError naming the file, row and column if it is not one.

    Measured cells (`tip_*`, `T_*`, `m*_*`) may be empty or `nan` (a gap: the sample keeps
    its other channels).  A row with a missing input (`t`, `L_*`, `F_*`), or whose `t` is
    not after the previous kept row's, is skipped and listed in `Recording.skipped_rows`;
    a file where `t` does not increase for most rows is refused.  Rows are parsed in
    blocks into arrays (8 bytes a cell); at most MAX_ROWS of them, a larger file refused
    up front from its size.  `progress`: a progress bar on stderr for a large file.
    """
    with open_user_file(path, "a SPEC §6 CSV recording (a rosbag2 bag directory holds a "
                        "metadata.yaml)", "r", newline="", encoding="utf-8") as fh:
        size = os.fstat(fh.fileno()).st_size
        reader = csv.reader(_lines(fh, path, size, progress))
        try:
            header = next(reader, None)
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: not a text (UTF-8) file: {exc.reason} at byte {exc.start}") from None
        if not header:
            raise ValueError(f"{path}: empty file, expected a header row")
        header = [h.strip() for h in header]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise ValueError(f"{path}: missing required column(s) {', '.join(missing)} (SPEC §6: "
                             f"{', '.join(REQUIRED)}, then optional T_*, m*_*)")
        if size > MAX_ROWS * len(header) * MAX_CELL_BYTES:
            raise ValueError(
                f"{path}: {size / 1e6:.1f} MB, more than {MAX_ROWS:,} rows of its {len(header)} "
                f"columns can take: {_too_long()}")
        blocks: list[np.ndarray] = []
        values: list[list[float]] = []
        row = -1
        try:
            for row, cells in enumerate(reader):
                if not cells or all(not c.strip() for c in cells):
                    continue  # a blank line
                if len(cells) != len(header):
                    raise ValueError(f"{path}: data row {row} (line {row + 2}) has {len(cells)} "
                                     f"values but the header has {len(header)} columns")
                values.append([row] + [_cell(path, row, c, x) for c, x in zip(header, cells, strict=True)])
                if len(values) == BLOCK_ROWS:
                    blocks.append(np.asarray(values, dtype=float))
                    values = []
                    if len(blocks) * BLOCK_ROWS > MAX_ROWS:
                        raise ValueError(f"{path}: more than {MAX_ROWS:,} rows: {_too_long()}")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: data row {row + 1} is not text (UTF-8): {exc.reason}") from None
        except csv.Error as exc:
            raise ValueError(f"{path}: data row {row + 1} (line {row + 3}): {exc}") from None
    blocks.append(np.asarray(values, dtype=float).reshape(-1, len(header) + 1))
    data = np.concatenate(blocks)
    del blocks, values
    file_rows, data = data[:, 0].astype(int), data[:, 1:]
    col = {name: data[:, i] for i, name in enumerate(header)}
    inputs = np.column_stack([col[c] for c in INPUTS])
    keep = np.isfinite(inputs).all(axis=1)
    t_all, last = col["t"], -np.inf
    for i in np.flatnonzero(keep):  # a time not after the previous kept sample's is skipped
        if t_all[i] <= last:
            keep[i] = False
        else:
            last = t_all[i]
    has_inputs = int(np.isfinite(inputs).all(axis=1).sum())
    late = has_inputs - int(keep.sum())  # rows skipped for a time not after the previous one
    if not keep.any():
        raise ValueError(f"{path}: no usable rows of {len(data)} (every row lacks an input "
                         "t, L_0..L_3, F_x..F_z)")
    if late > TIME_SKIP_LIMIT * has_inputs:
        equal = np.ptp(t_all[np.isfinite(t_all)]) == 0
        raise ValueError(
            f"{path}: {'every row has the same t' if equal else 't does not increase'}: "
            f"{late} of {has_inputs} rows with inputs have a t not after the previous row's "
            f"and would be skipped, {int(keep.sum())} usable; SPEC §6 needs t increasing (s; "
            "sort the rows by time, or check the time column's unit and origin)")
    col = {name: v[keep] for name, v in col.items()}

    def block(names: list[str] | tuple[str, ...]) -> np.ndarray:
        return np.column_stack([col[c] for c in names])

    t = col["t"]
    T = None
    if any(c in col for c in TENSIONS):
        if not all(c in col for c in TENSIONS):
            raise ValueError(f"{path}: tensions need all of {', '.join(TENSIONS)}")
        T = block(TENSIONS)
    marker_names = [c for c in header if _MARKER.match(c)]
    markers = None
    if marker_names:
        n = max(int(_MARKER.match(c).group(1)) for c in marker_names)
        expected = marker_columns(n)
        if sorted(marker_names) != sorted(expected):
            raise ValueError(f"{path}: marker columns must be complete m1_x .. m{n}_z")
        markers = block(expected).reshape(len(t), n, 3)
    known = set(REQUIRED) | set(TENSIONS) | set(marker_names)
    extra = {c: col[c] for c in header if c not in known}
    return Recording(t, block(REQUIRED[1:5]), block(REQUIRED[5:8]), block(REQUIRED[8:11]),
                     T, markers, extra, file_rows[keep], tuple(int(r) for r in file_rows[~keep]))
