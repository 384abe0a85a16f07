"""User-facing errors.

`InputError` marks a mistake in what the user gave us (a file, an option, a value). The CLIs
print its message on one line and exit with status 2, without a traceback; every other exception
is a bug and keeps its traceback.
"""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad user input: the message names the file (or option) and the problem."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)
