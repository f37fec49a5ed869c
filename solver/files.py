"""Files a user names (a robot TOML, a recording), opened with errors that name them.

Every way the open can fail (missing, a directory, no permission, any other OS error)
becomes one ValueError "PATH: what is wrong", which the `hrm` commands print without a
traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, Any


def open_user_file(path: str | Path, kind: str, mode: str = "rb", **kwargs: Any) -> IO:
    """`open(path, mode, **kwargs)`; ValueError naming the file and, for a directory, the
    `kind` of file that was expected."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{p}: is a directory, not {kind}")
    try:
        return open(p, mode, **kwargs)
    except FileNotFoundError:
        raise ValueError(f"{p}: no such file") from None
    except PermissionError:
        raise ValueError(f"{p}: permission denied") from None
    except OSError as exc:
        raise ValueError(f"{p}: cannot be read: {exc.strerror or exc}") from None
