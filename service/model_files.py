"""The model files a reload may name: never a client's path.

A reload re-reads the service's own model file (`--model`, or the one last reloaded), or
loads a model from the directory named at start (`--model-dir DIR`) by its *name*: `NAME`
or `NAME.toml` is `DIR/NAME.toml`.  A name is a plain file name (letters, digits, `.`,
`_`, `-`); separators, `..`, absolute paths and links out of the directory are refused, so
a peer on the network can make the service open nothing but the models it was given.
"""

from __future__ import annotations

from pathlib import Path

from .schema import FILE_NAME_RULE, is_file_name


class ModelFiles:
    """The `--model-dir` directory (None: a reload can only re-read the current file)."""

    def __init__(self, directory: str | Path | None) -> None:
        self.directory = None if directory is None else Path(directory).resolve()
        if self.directory is not None and not self.directory.is_dir():
            raise ValueError(f"--model-dir {directory}: not a directory")

    def path_of(self, name: object) -> Path:
        """The file of model `name` in the directory; ValueError saying what may be named."""
        if self.directory is None:
            raise ValueError("this service loads models by name only from its --model-dir, "
                             "and has none; a reload without a name re-reads its --model file")
        if not is_file_name(name):
            raise ValueError(f"model name {repr(name)[:80]} is not allowed: the name of a file "
                             f"in the service's --model-dir ({FILE_NAME_RULE}; "
                             f"{self.names_text()}), not a path")
        path = self.directory / (name if name.endswith(".toml") else f"{name}.toml")
        if path.resolve().parent != self.directory:
            raise ValueError(f"model {name!r} links out of the --model-dir {self.directory}")
        if not path.is_file():
            raise ValueError(f"no model {name!r} in the --model-dir {self.directory} "
                             f"({self.names_text()})")
        return path

    def names(self) -> list[str]:
        """The models the directory holds now (file stems of *.toml)."""
        if self.directory is None:
            return []
        return sorted(p.stem for p in self.directory.glob("*.toml") if is_file_name(p.name))

    def names_text(self) -> str:
        names = self.names()
        return "models: " + ", ".join(names[:20]) + (" ..." if len(names) > 20 else "") \
            if names else "it holds no *.toml"
