"""The one exception hierarchy of bslam.

Every error raised on purpose by bslam derives from :class:`BslamError`, so a user can catch
them all with one ``except``. Messages name the file, line, field or argument at fault.
"""

from __future__ import annotations

__all__ = [
    "BslamError",
    "InputError",
    "PoseError",
    "TimestampError",
    "FileFormatError",
    "ConfigError",
    "SceneError",
    "BackendError",
    "RenderError",
    "VOError",
    "ExternalToolError",
    "FusionError",
    "OutputError",
    "RunFolderError",
]


class BslamError(Exception):
    """Base class of every error bslam raises on purpose."""


class InputError(BslamError, ValueError):
    """An argument has the wrong shape, type or value."""


class PoseError(InputError):
    """A pose is not a valid rigid transform (NaN, non-orthonormal rotation, det != +1)."""


class TimestampError(InputError):
    """Timestamps are not finite or not strictly increasing."""


class FileFormatError(BslamError):
    """A file could not be parsed; the message names the file and the line or field."""

    def __init__(self, message: str, path: object = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class ConfigError(BslamError):
    """A configuration key is unknown or its value is invalid."""


class SceneError(BslamError):
    """A scene cannot be loaded (malformed XML, missing mesh, texture or plugin)."""


class BackendError(BslamError):
    """No usable Mitsuba variant, or a requested variant is unavailable."""


class RenderError(BslamError):
    """Rendering failed."""


class VOError(BslamError):
    """Visual odometry failed or its result is unusable."""


class ExternalToolError(BslamError):
    """An external program (e.g. upstream ``dso_dataset``) is missing, crashed or timed out."""


class FusionError(BslamError):
    """A fusion filter received inconsistent inputs or diverged."""


class OutputError(BslamError):
    """An output file or folder cannot be written (not a folder, not writable, disk full); names the path."""


class RunFolderError(OutputError):
    """A run folder belongs to another experiment, is not a run folder, or another run is using it."""
