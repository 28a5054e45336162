"""The refusals a user can fix: every one is a ``UserError``.

The command line prints a ``UserError`` in one line, naming the file or the field and what was
expected, and exits 2; anything else is a bug and keeps its traceback. This module imports
nothing heavy, so that the CLI can tell the two apart without loading torch, pandas or MLflow.
"""

from pathlib import Path


class UserError(Exception):
    """A mistake in what the user gave (a file, a value, a name), not in the code."""


class ConfigError(UserError, ValueError):
    """A configuration value that cannot work: names the source, the field and what was expected."""


class UnknownName(UserError, KeyError):
    """A name no registry, pool or spec knows (a ``KeyError`` too, for callers that catch one)."""

    def __str__(self) -> str:  # a KeyError quotes its message; this one reads as written
        return str(self.args[0]) if self.args else ""


class DataError(UserError, ValueError):
    """Bad input on disk; the message names the file, the field and what was expected."""


def read_text(path, error: type[UserError] = DataError) -> str:
    """A text file's contents; bytes that are not UTF-8 are an ``error`` naming the file."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not a text file (byte {e.start} is not UTF-8)") from None
