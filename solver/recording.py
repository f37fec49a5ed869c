"""A recording of a robot as arrays (SPEC §6): what the diagnosis reads, in SI units.

Reading and writing the CSV files is `clients.recording`'s job; this is the data alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Recording:
    """Samples: t (N,) s, commands L (N,4) m, tip force F (N,3) N (base frame), measured tip
    (N,3) m, optional tensions T (N,4) N and markers (N,n,3) m; other columns in `extra`."""

    t: np.ndarray
    L: np.ndarray
    F: np.ndarray
    tip: np.ndarray
    T: np.ndarray | None = None
    markers: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def of(cls, rec: object) -> Recording:
        """The arrays of any object with attributes t, L, F, tip[, T, markers] (a simulation)."""
        def arr(name: str) -> np.ndarray | None:
            v = getattr(rec, name, None)
            return None if v is None else np.asarray(v, dtype=float)
        return cls(arr("t"), arr("L"), arr("F"), arr("tip"), arr("T"), arr("markers"))

    def __len__(self) -> int:
        return int(self.t.shape[0])
