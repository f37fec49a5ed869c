"""Where captures go: one directory the service owns, bounded in count and bytes.

A client never names a path: at most a file *name* (letters, digits, `.`, `_`, `-`; no
separator, no `..`), which becomes `capture-NAME.csv` in the service's capture directory.
Every file is created exclusively (`O_EXCL`), so nothing is ever overwritten: a name
taken already, even within the same second, gets `-2`, `-3`, ... appended.  After each
capture the oldest `capture-*.csv` files (by modification time) are deleted until at most
`keep` remain and they total at most `max_bytes`; the newest is always kept.  Only files
named `capture-*.csv` are ever deleted, so pointing `--capture-dir` at a directory of
other recordings loses none of them.

The default directory is `$XDG_STATE_HOME/hrm/captures`, else
`~/.local/state/hrm/captures`: never the working directory, so a service run from a
checkout leaves nothing in it.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from .schema import FILE_NAME_RULE, is_file_name

#: prefix of every capture file (the only files the store deletes)
PREFIX = "capture-"
#: captures kept, and their total size (MB), unless configured otherwise
DEFAULT_KEEP = 20
DEFAULT_MAX_MB = 500.0


def default_capture_dir() -> Path:
    """`$XDG_STATE_HOME/hrm/captures`, else `~/.local/state/hrm/captures`."""
    state = os.environ.get("XDG_STATE_HOME")
    base = Path(state) if state and Path(state).is_absolute() else Path.home() / ".local" / "state"
    return base / "hrm" / "captures"


def capture_stem(name: str) -> str:
    """`capture-NAME` of a client's file name (a trailing `.csv` dropped); ValueError, saying
    what is allowed, for anything that could leave the directory or hide a file."""
    stem = name[:-4] if isinstance(name, str) and name.endswith(".csv") else name
    if not is_file_name(stem):
        raise ValueError(f"capture name {repr(name)[:80]} is not allowed: a file name only "
                         f"({FILE_NAME_RULE}), written in the service's capture directory")
    return stem if stem.startswith(PREFIX) else PREFIX + stem


class CaptureStore:
    """The capture directory: unique new files, the oldest deleted beyond the bounds."""

    def __init__(self, directory: str | Path | None = None, keep: int = DEFAULT_KEEP,
                 max_mb: float = DEFAULT_MAX_MB) -> None:
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"--capture-keep must be an integer >= 1, got {keep!r}")
        if not max_mb > 0:
            raise ValueError(f"--capture-max-mb must be positive, got {max_mb!r}")
        self.directory = Path(directory) if directory is not None else default_capture_dir()
        self.keep, self.max_bytes = keep, int(max_mb * 1e6)
        self._lock = threading.Lock()

    def new_file(self, name: str | None, reason: str) -> Path:
        """Create (empty, exclusively) the file for a capture named `name` (None: a time
        stamp and the reason) and return its path."""
        stem = capture_stem(name) if name is not None else \
            f"{PREFIX}{time.strftime('%Y%m%d-%H%M%S')}-{reason}"
        self.directory.mkdir(parents=True, exist_ok=True)
        for i in range(1, 10_000):
            path = self.directory / (f"{stem}.csv" if i == 1 else f"{stem}-{i}.csv")
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
            except FileExistsError:
                continue
            return path
        raise ValueError(f"{self.directory}: 9,999 captures named {stem!r} exist already")

    def files(self) -> list[Path]:
        """The capture files, oldest first."""
        found = []
        for p in self.directory.glob(f"{PREFIX}*.csv"):
            try:
                found.append((p.stat().st_mtime_ns, p.name, p))
            except FileNotFoundError:  # deleted meanwhile
                continue
        return [p for _, _, p in sorted(found)]

    def prune(self, newest: Path) -> list[Path]:
        """Delete the oldest captures beyond `keep` files or `max_bytes` in total, never
        `newest`; the paths deleted."""
        with self._lock:
            files = [p for p in self.files() if p != newest] + [newest]
            sizes = {p: p.stat().st_size if p.exists() else 0 for p in files}
            total = sum(sizes.values())
            removed = []
            while len(files) > 1 and (len(files) > self.keep or total > self.max_bytes):
                old = files.pop(0)
                old.unlink(missing_ok=True)
                total -= sizes[old]
                removed.append(old)
            return removed

    def describe(self) -> dict[str, object]:
        """Plain values for the status reply."""
        return {"capture_dir": str(self.directory), "capture_keep": self.keep,
                "capture_max_mb": self.max_bytes / 1e6}
