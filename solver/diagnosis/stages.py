"""Wall-clock time per stage of the diagnosis, so that a user sees what costs."""

from __future__ import annotations

import time


class Stages:
    """Seconds spent per named stage, in the order the stages first ended; a stage runs
    from the end of the previous one (or the creation) to its `done`."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._start = time.perf_counter()

    def done(self, name: str) -> None:
        """End stage `name` now (a repeated name adds up)."""
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._start
        self._start = now
