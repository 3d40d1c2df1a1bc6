"""The one error family of softarm.

Every error a user can cause (bad file, missing topic, wrong units, data that cannot identify the
requested parameters) is a :class:`SoftarmError`.  Subclasses also inherit the matching builtin so
that ``except ValueError`` keeps working for callers who do not know this package.  Messages are one
line and say what was wrong and how to fix it; the command line prints that line and exits 2.
"""

from __future__ import annotations

__all__ = [
    "SoftarmError",
    "ParameterError",
    "ShapeError",
    "DataError",
    "FileFormatError",
    "NotIdentifiableError",
    "OutputExistsError",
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
