"""User-facing errors.

Anything a user can cause (a missing file, a malformed config, an unknown object) raises
:class:`Mpf6dError` with one line that says what is wrong and where. The CLI prints that line and exits
with status 2, never a traceback. Programming errors stay ordinary exceptions.
"""
from __future__ import annotations

from pathlib import Path


class Mpf6dError(Exception):
    """An error caused by the user's input, with a message that says what to fix."""

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class DataError(Mpf6dError):
    """A dataset is missing, malformed or inconsistent (wrong units, unknown objects, bad images)."""


class ConfigError(Mpf6dError):
    """A config file or override is malformed, names an unknown key, or conflicts with a checkpoint."""
