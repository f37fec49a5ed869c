"""Recordings in the SPEC §6 CSV format: read and write, validated, as numpy arrays.

Columns: `t` (s, any origin, increasing), `L_0..L_3` (m), `F_x, F_y, F_z` (N, base
frame), `tip_x, tip_y, tip_z` (m, measured), optional `T_0..T_3` (N) and
`m{i}_x, m{i}_y, m{i}_z` for i = 1..n (m).  Any other column is kept, as floats,
in `Recording.extra` (for example the estimate columns `hrm record` adds).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from solver.recording import Recording

REQUIRED = ("t", "L_0", "L_1", "L_2", "L_3", "F_x", "F_y", "F_z", "tip_x", "tip_y", "tip_z")
TENSIONS = ("T_0", "T_1", "T_2", "T_3")
XYZ = ("x", "y", "z")
_MARKER = re.compile(r"^m(\d+)_([xyz])$")


def marker_columns(n: int) -> list[str]:
    """m1_x, m1_y, m1_z, ..., mn_z."""
    return [f"m{i}_{a}" for i in range(1, n + 1) for a in XYZ]


def read_recording(path: str | Path) -> Recording:
    """Load a SPEC §6 CSV; ValueError naming the file and the problem if it is not one."""
    with open(path, newline="") as fh:
        header = next(csv.reader(fh), None)
    if not header:
        raise ValueError(f"{path}: empty file, expected a header row")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ValueError(f"{path}: missing required column(s) {', '.join(missing)}")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: not a numeric CSV: {exc}") from None
    if data.shape[1] != len(header):
        raise ValueError(f"{path}: {data.shape[1]} values per row but {len(header)} columns")
    col = {name: data[:, i] for i, name in enumerate(header)}

    def block(names: list[str] | tuple[str, ...]) -> np.ndarray:
        return np.column_stack([col[c] for c in names])

    t = col["t"]
    if np.any(np.diff(t) <= 0):
        raise ValueError(f"{path}: column t must be increasing")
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
                     T, markers, extra)


def write_recording(
    path: str | Path,
    t: np.ndarray,
    L: np.ndarray,
    F: np.ndarray,
    tip: np.ndarray,
    T: np.ndarray | None = None,
    markers: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a SPEC §6 CSV (full float precision); returns the path."""
    t = np.asarray(t, dtype=float)
    n = len(t)
    names = list(REQUIRED)
    blocks = [t[:, None], np.asarray(L, float).reshape(n, 4), np.asarray(F, float).reshape(n, 3),
              np.asarray(tip, float).reshape(n, 3)]
    if T is not None:
        names += TENSIONS
        blocks.append(np.asarray(T, float).reshape(n, 4))
    if markers is not None:
        m = np.asarray(markers, float)
        names += marker_columns(m.shape[1])
        blocks.append(m.reshape(n, -1))
    for name, values in (extra or {}).items():
        names.append(name)
        blocks.append(np.asarray(values, float).reshape(n, 1))
    data = np.hstack(blocks)
    if n > 1 and np.any(np.diff(t) <= 0):
        raise ValueError("t must be increasing")
    path = Path(path)
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    return path
