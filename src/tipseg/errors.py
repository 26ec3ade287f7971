"""Errors for bad input.

Every problem a user can cause (a malformed file, a missing mesh, an out-of-range field) raises a
:class:`TipsegError` whose message is one readable line naming the file and the problem. The CLI
prints that line and exits with code 2; no traceback unless ``--debug``.
"""

from __future__ import annotations

from pathlib import Path


class TipsegError(Exception):
    """A problem with the user's input, reported as one line: ``<where>: <what>``."""

    def __init__(self, message: str, where: str | Path | None = None):
        self.where = None if where is None else str(where)
        self.problem = message
        super().__init__(f"{self.where}: {message}" if self.where else message)


class DataFormatError(TipsegError):
    """A dataset file does not follow docs/data-format.md."""


class QuaternionError(DataFormatError):
    """A quaternion is not (close to) unit norm."""
