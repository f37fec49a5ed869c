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
import re
from pathlib import Path

import numpy as np

from service.recording import REQUIRED, TENSIONS, marker_columns, write_recording
from solver.recording import Recording

__all__ = ["REQUIRED", "TENSIONS", "marker_columns", "read_recording", "write_recording"]

_MARKER = re.compile(r"^m(\d+)_([xyz])$")
INPUTS = REQUIRED[:8]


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


def read_recording(path: str | Path) -> Recording:
    """Load a SPEC §6 CSV; ValueError naming the file, row and column if it is not one.

    Measured cells (`tip_*`, `T_*`, `m*_*`) may be empty or `nan` (a gap: the sample keeps
    its other channels).  A row with a missing input (`t`, `L_*`, `F_*`), or whose `t` is
    not after the previous kept row's, is skipped and listed in `Recording.skipped_rows`.
    """
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if not header:
            raise ValueError(f"{path}: empty file, expected a header row")
        header = [h.strip() for h in header]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            raise ValueError(f"{path}: missing required column(s) {', '.join(missing)}")
        values: list[list[float]] = []
        for row, cells in enumerate(reader):
            if not cells or all(not c.strip() for c in cells):
                continue  # a blank line
            if len(cells) != len(header):
                raise ValueError(f"{path}: data row {row} (line {row + 2}) has {len(cells)} values "
                                 f"but the header has {len(header)} columns")
            values.append([row] + [_cell(path, row, c, x) for c, x in zip(header, cells, strict=True)])
    data = np.asarray(values, dtype=float).reshape(-1, len(header) + 1)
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
    if not keep.any():
        raise ValueError(f"{path}: no usable rows (every row lacks an input or a later time)")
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
