"""A recording of a robot as arrays (SPEC §6): what the diagnosis reads, in SI units.

Reading and writing the CSV files is `clients.recording`'s job; this is the data alone.
Measured channels may have gaps: a missing tip, tension or marker coordinate is `nan`
(the sample keeps its inputs and every channel it does have).  Inputs never have gaps:
a row with a missing input was skipped when the file was read, and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Recording:
    """Samples: t (N,) s, commands L (N,4) m, tip force F (N,3) N (base frame), measured tip
    (N,3) m, optional tensions T (N,4) N and markers (N,n,3) m (`nan` where a measured
    value is missing); other columns in `extra`.

    `rows` (N,) are the samples' data-row indices in the file (0 = the first row after
    the header; default 0..N-1), `skipped_rows` the file's rows that were not used
    (a missing or non-finite input, or a time not after the previous sample's).
    """

    t: np.ndarray
    L: np.ndarray
    F: np.ndarray
    tip: np.ndarray
    T: np.ndarray | None = None
    markers: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    rows: np.ndarray | None = None
    skipped_rows: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.rows is None:
            object.__setattr__(self, "rows", np.arange(self.t.shape[0]))

    @classmethod
    def of(cls, rec: object) -> Recording:
        """The arrays of any object with attributes t, L, F, tip[, T, markers] (a simulation)."""
        def arr(name: str) -> np.ndarray | None:
            v = getattr(rec, name, None)
            return None if v is None else np.asarray(v, dtype=float)
        return cls(arr("t"), arr("L"), arr("F"), arr("tip"), arr("T"), arr("markers"))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def total_rows(self) -> int:
        """Data rows in the source: the samples plus the skipped rows."""
        return len(self) + len(self.skipped_rows)

    @property
    def tip_missing(self) -> np.ndarray:
        """(N,) True where the measured tip is missing (any coordinate `nan`)."""
        return ~np.isfinite(self.tip).all(axis=1)

    def with_measured(self, tip: np.ndarray, markers: np.ndarray | None,
                      T: np.ndarray | None) -> Recording:
        """The same samples with other measured channels (e.g. outliers set to `nan`)."""
        return Recording(self.t, self.L, self.F, tip, T, markers, self.extra, self.rows,
                         self.skipped_rows)
