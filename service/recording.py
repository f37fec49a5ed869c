"""SPEC §6 recordings written as CSV: the column names and the writer, shared by the
service (its health captures) and the clients (`clients.recording` reads and re-exports).

Columns: `t` (s, any origin, increasing), `L_0..L_3` (m), `F_x, F_y, F_z` (N, base
frame), `tip_x, tip_y, tip_z` (m, measured), optional `T_0..T_3` (N) and
`m{i}_x, m{i}_y, m{i}_z` for i = 1..n (m), then any extra columns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

REQUIRED = ("t", "L_0", "L_1", "L_2", "L_3", "F_x", "F_y", "F_z", "tip_x", "tip_y", "tip_z")
TENSIONS = ("T_0", "T_1", "T_2", "T_3")
XYZ = ("x", "y", "z")


def marker_columns(n: int) -> list[str]:
    """m1_x, m1_y, m1_z, ..., mn_z."""
    return [f"m{i}_{a}" for i in range(1, n + 1) for a in XYZ]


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
    with open(path, "w", newline="") as fh:  # a missing value (nan) is an empty cell
        fh.write(",".join(names) + "\n")
        for row in data:
            fh.write(",".join("" if np.isnan(v) else f"{v:.17g}" for v in row) + "\n")
    return path
