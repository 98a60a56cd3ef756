"""The error taxonomy, in one place.

- ``DemoforgeError`` and its subclasses are user errors: bad input, a bad option, an output
  in the way. The command line prints them as one line naming the file, episode and frame
  (exit status 2).
- An ``OSError`` about a path the user gave (disk full, file-size limit, permission, not a
  directory, missing) is a user error too: ``os_error_message`` names the path.
- Every other exception is a bug: the command line exits with status 1, prints one line and
  writes the traceback to a log file whose path it prints.
"""

from __future__ import annotations

import errno
from pathlib import Path
from typing import Any


class DemoforgeError(Exception):
    """A user error. ``file``, ``episode`` and ``frame`` say where, and lead the message
    (``FILE: episode E, frame F: message``) unless it names them already."""

    def __init__(
        self,
        message: str = "",
        *,
        file: str | Path | None = None,
        episode: int | None = None,
        frame: int | None = None,
    ) -> None:
        super().__init__(message)
        self.file = None if file is None else str(file)
        self.episode, self.frame = episode, frame

    def __str__(self) -> str:
        message = super().__str__()
        where = []
        if self.file is not None and self.file not in message:
            where.append(self.file)
        parts = (("episode", self.episode), ("frame", self.frame))
        place = ", ".join(f"{name} {value}" for name, value in parts if value is not None)
        if place and place not in message:
            where.append(place)
        return ": ".join([*where, message]) if where else message

    def __reduce__(self) -> tuple[Any, ...]:  # survives a worker process (pickle)
        return (_rebuild, (type(self), self.args, self.__dict__))


def _rebuild(cls: type, args: tuple, state: dict) -> DemoforgeError:
    error = cls.__new__(cls, *args)
    Exception.__init__(error, *args)
    error.__dict__.update(state)
    return error


class OptionError(DemoforgeError, ValueError):
    """An option value that makes no sense (checked before any work starts)."""


class InputError(DemoforgeError, ValueError):
    """An input file or folder that cannot be used as it is."""


class VideoDecodeError(InputError):
    """A video that does not decode: names the file, the episode and the frame."""


class MemoryBudgetError(OptionError):
    """The work would need more memory than the budget (``--max-memory``)."""


# errno -> what the user can do about it
_USER_ERRNOS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is exhausted",
    errno.EFBIG: "the file-size limit was reached (ulimit -f)",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "the file system is read-only",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "it is a folder, not a file",
    errno.ENOENT: "no such file or folder",
    errno.ENAMETOOLONG: "the name is too long",
    errno.ELOOP: "too many symbolic links",
    errno.EEXIST: "it exists already",
}


def os_error_message(exc: BaseException, path: str | Path | None = None) -> str | None:
    """One line for an OS error about the user's files (naming the path: the error's own, else
    ``path``), or None when it is no such error."""
    if not isinstance(exc, OSError) or exc.errno not in _USER_ERRNOS:
        return None
    where = exc.filename if exc.filename is not None else path
    detail = _USER_ERRNOS[exc.errno]
    target = f" -> {exc.filename2}" if exc.filename2 is not None else ""
    name = errno.errorcode.get(exc.errno, str(exc.errno))
    if where is None:
        return f"{detail} ({name}); the path was not reported"
    return f"{where}{target}: {detail} ({name})"


def user_error_message(exc: BaseException) -> str | None:
    """The one-line message of a user error, or None: ``exc`` is a bug."""
    if isinstance(exc, DemoforgeError):
        return str(exc)
    return os_error_message(exc)
