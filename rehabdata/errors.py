"""Exception hierarchy of the core package.

Every error a user can cause (a bad argument, file or config value) derives from
:class:`UserError`; the CLI turns it into one line on stderr and exit code 2.
Each layer (drivers, recorders, datasets, analysis) subclasses these.
"""

import os
import stat
from pathlib import Path


class RehabError(Exception):
    """Base of every rehabdata error."""


class UserError(RehabError):
    """A mistake the user can fix: bad argument, file, or configuration value."""


class ConfigError(UserError):
    """A configuration file or value is invalid."""


class KinematicsError(RehabError):
    """A kinematic query has no valid answer (out of reach, beyond limits)."""


class UnreachableError(KinematicsError, UserError):
    """A handle position lies outside the robot's reachable workspace or limits."""


#: the largest plan or config file read (ours are a few KiB; a bigger one is a wrong file)
MAX_TEXT_FILE_BYTES = 1 << 20


def read_text_file(path: str | os.PathLike, what: str, error: type[UserError] = UserError) -> str:
    """The UTF-8 text of a small file the user names (a plan, a config). A file that is missing,
    a folder, not a regular file (a device such as /dev/zero, or a named pipe: reading either
    would never end), over :data:`MAX_TEXT_FILE_BYTES`, unreadable or not UTF-8 is ``error``
    with one line naming the file and what is wrong."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # (a pipe with no writer: no wait)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as e:  # no permission, a dangling link, ...
        raise error(f"{path}: cannot be read: {e.strerror or e}") from None
    st = os.fstat(fd)
    problem = ""
    if stat.S_ISDIR(st.st_mode):
        problem = f"a folder, not a {what}"
    elif not stat.S_ISREG(st.st_mode):
        problem = f"not a regular file (a device or a pipe), not a {what}"
    elif st.st_size > MAX_TEXT_FILE_BYTES:
        problem = f"{st.st_size} bytes, too big for a {what} (at most {MAX_TEXT_FILE_BYTES})"
    if problem:
        os.close(fd)
        raise error(f"{path}: {problem}")
    with os.fdopen(fd, "rb") as f:
        try:
            data = f.read(MAX_TEXT_FILE_BYTES + 1)
        except OSError as e:  # an I/O error (e.g. /proc/self/mem)
            raise error(f"{path}: cannot be read: {e.strerror or e}") from None
    if len(data) > MAX_TEXT_FILE_BYTES:  # (grew while read, or a /proc file that says 0 bytes)
        raise error(f"{path}: too big for a {what} (at most {MAX_TEXT_FILE_BYTES} bytes)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (UTF-8)") from None


def first_line(e: BaseException) -> str:
    """An exception's message cut to its first non-empty line (a library's error may run to a
    dozen lines of advice; the user gets one), or its type's name when it has none."""
    for line in str(e).splitlines():
        if line.strip():
            return line.strip()
    return type(e).__name__
