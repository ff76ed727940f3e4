"""Exception hierarchy of the core package.

Every error a user can cause (a bad argument, file or config value) derives from
:class:`UserError`; the CLI turns it into one line on stderr and exit code 2.
Each layer (drivers, recorders, datasets, analysis) subclasses these.
"""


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


def first_line(e: BaseException) -> str:
    """An exception's message cut to its first non-empty line (a library's error may run to a
    dozen lines of advice; the user gets one), or its type's name when it has none."""
    for line in str(e).splitlines():
        if line.strip():
            return line.strip()
    return type(e).__name__
