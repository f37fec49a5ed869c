"""TOML files read with errors a user can act on: the file, the line, the key.

`read_toml` turns every way a file can fail to open or parse into one ValueError naming
the file (and the line, for a syntax error); `located` names the line of the key an
error is about, so "rolling_radius must be ... got 1e300" reads as
"robot.toml line 3: rolling_radius must be ...".
"""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Any

from .files import open_user_file

#: largest TOML file read (bytes): a model file is a few kB
MAX_TOML_BYTES = 1 << 20


def read_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    """The parsed tables of TOML file `path` and its text; ValueError naming the file (and
    the line of a syntax error) if it is missing, a directory, unreadable, too large,
    not UTF-8 or not TOML."""
    p = Path(path)
    with open_user_file(p, "a TOML file") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > MAX_TOML_BYTES:
            raise ValueError(f"{p}: {size} bytes; a model file is at most {MAX_TOML_BYTES} bytes")
        data = fh.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{p}: not a text (UTF-8) file: {exc.reason} at byte {exc.start}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML: {exc}") from None


def table(data: dict[str, Any], name: str, path: str | Path) -> dict[str, Any]:
    """Table `name` of `data` ({} when absent); ValueError if the key holds something else."""
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise ValueError(f"{path}: `{name}` must be a table ([{name}] with keys below it), "
                         f"got {type(value).__name__} {value!r}")
    return value


def located(path: str | Path, text: str, keys: list[str], exc: ValueError) -> ValueError:
    """`exc` prefixed with the file and the line of the first of `keys` the message names."""
    message = str(exc)
    for key in keys:
        if re.search(rf"(?<![\w.]){re.escape(key)}(?![\w])", message):
            m = re.search(rf"^\s*{re.escape(key)}\s*=", text, re.MULTILINE)
            if m:
                line = text.count("\n", 0, m.start()) + 1
                return ValueError(f"{path} line {line}: {message}")
    return ValueError(f"{path}: {message}")
