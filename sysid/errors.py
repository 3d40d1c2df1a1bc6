"""The one error family of softarm.

Every error a user can cause (bad file, missing topic, wrong units, data that cannot identify the
requested parameters) is a :class:`SoftarmError`.  Subclasses also inherit the matching builtin so
that ``except ValueError`` keeps working for callers who do not know this package.  Messages are one
line and say what was wrong and how to fix it; the command line prints that line and exits 2.
"""

from __future__ import annotations

import os

__all__ = [
    "SoftarmError",
    "ParameterError",
    "ShapeError",
    "DataError",
    "FileFormatError",
    "NotIdentifiableError",
    "OutputExistsError",
    "OutputError",
]


class SoftarmError(Exception):
    """Base class of every error softarm raises on purpose."""


class ParameterError(SoftarmError, ValueError):
    """A physical parameter or a setting is invalid (wrong sign, wrong count, out of range)."""


class ShapeError(SoftarmError, ValueError):
    """An array has the wrong shape or dimension."""


class DataError(SoftarmError, ValueError):
    """Recorded data are unusable as given (NaN, non-monotonic time, missing channel, ...)."""


class FileFormatError(SoftarmError, OSError):
    """A file cannot be read or written in the format it claims to be."""


class NotIdentifiableError(SoftarmError, ValueError):
    """The data cannot determine the parameters that were asked for."""


class OutputExistsError(SoftarmError, FileExistsError):
    """An output already exists and ``force`` was not given."""


class OutputError(SoftarmError, OSError):
    """An output cannot be written where it was asked for.

    Raised for an operating-system failure while writing (read-only file system, permission, no
    space left, file-size limit, a path component that is a file) and for an output path that
    would overwrite or lie inside an input.  The message is one line naming the path, the cause
    and the fix; ``path`` and ``errno`` (None when no system call failed) say the same for code.
    """

    def __init__(self, message: str, *, path: str | None = None, errno: int | None = None) -> None:
        super().__init__(message)
        self.path = path
        self.filename = path
        self.errno = errno
        if errno is not None:
            self.strerror = os.strerror(errno)

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
