"""The last seconds of inputs and measurements, kept for diagnosis (fixed memory).

One row per paired measurement: its time t (s, the sender's clock), the commands L (4,) m
and the tip force F (3,) N (base frame) at that time, the measured tip (3,) m and markers
(n, 3) m as the tracker reported them (tracker frame, nan where missing), and the load
cells' tensions (4,) N when the commands carry them.  `write` saves a window as a SPEC §6
recording that `hrm diagnose` reads.  The ring is allocated, and every page touched, at
the first measurement (a service without a tracker pays nothing), so resident memory
does not creep up while it fills: 30,000 rows of a 10-joint robot are 10.8 MB.  Its size is
bounded in bytes as well as rows (`CAPTURE_BYTES`): a long robot keeps fewer seconds.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .recording import write_recording

#: rows of the ring: 30 s at 1 kHz
CAPTURE_ROWS = 30_000
#: bytes of the ring at most: 64 MiB (30,000 rows up to 88 joints; 2,782 rows at 1,000)
CAPTURE_BYTES = 64 * 2**20


def capture_rows(n_markers: int, rows: int = CAPTURE_ROWS) -> int:
    """Rows the ring keeps for a robot of `n_markers` markers: `rows`, or fewer within CAPTURE_BYTES."""
    return max(1, min(rows, CAPTURE_BYTES // (8 * (15 + 3 * n_markers))))


class CaptureRing:
    """A ring of the last `rows` paired measurements (SPEC §6 columns); thread-safe."""

    def __init__(self, n_markers: int, rows: int = CAPTURE_ROWS) -> None:
        self.rows = capture_rows(n_markers, rows)
        self.n_markers = n_markers
        self._data: np.ndarray | None = None
        self._n = 0
        self._lock = threading.Lock()

    def add(self, t: float, L: np.ndarray, F: np.ndarray, tip: np.ndarray | None,
            markers: np.ndarray | None, T: np.ndarray | None) -> None:
        """Append one row (a t not after the last row's is skipped: §6 needs t increasing)."""
        with self._lock:
            if self._data is None:
                self._data = np.full((self.rows, 15 + 3 * self.n_markers), np.nan)
            if self._n and t <= self._data[(self._n - 1) % self.rows, 0]:
                return
            row = self._data[self._n % self.rows]
            row[:] = np.nan
            row[0] = t
            row[1:5] = L
            row[5:8] = F
            if tip is not None:
                row[8:11] = tip
            if T is not None:
                row[11:15] = T
            if markers is not None:
                row[15:] = np.asarray(markers).ravel()
            self._n += 1

    def __len__(self) -> int:
        return min(self._n, self.rows)

    def window(self, seconds: float, end: float | None = None) -> np.ndarray:
        """Rows (oldest first) with t in (end - seconds, end] (end: the newest row's t)."""
        with self._lock:
            if self._data is None:
                return np.empty((0, 15 + 3 * self.n_markers))
            idx = np.arange(self._n - min(self._n, self.rows), self._n) % self.rows
            data = self._data[idx]  # fancy indexing: a copy
        if not len(data):
            return data
        end = data[-1, 0] if end is None else end
        return data[(data[:, 0] > end - seconds) & (data[:, 0] <= end)]

    def write(
        self, path: str | Path | Callable[[], Path], seconds: float, end: float | None = None
    ) -> tuple[Path, int, float, float]:
        """Save the last `seconds` (up to `end`) as a SPEC §6 CSV; (path, rows, first and last
        t written, s).  `path` may be a function making the file, called only once there is
        something to write.  Columns of tensions and markers appear only when some row has
        them.  ValueError when empty."""
        data = self.window(seconds, end)
        if len(data) < 2:
            raise ValueError(f"only {len(data)} measurement(s) in the last {seconds:g} s: "
                             "nothing to capture (are tip or markers published on sensor/markers?)")
        T = data[:, 11:15]
        mk = data[:, 15:].reshape(len(data), self.n_markers, 3)
        path = Path(path() if callable(path) else path)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_recording(path, data[:, 0], data[:, 1:5], data[:, 5:8], data[:, 8:11],
                        T if np.isfinite(T).any() else None,
                        mk if self.n_markers and np.isfinite(mk).any() else None)
        return path, len(data), float(data[0, 0]), float(data[-1, 0])
