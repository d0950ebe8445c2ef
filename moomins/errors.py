"""The error types moomins raises for problems a user can fix.

Every entry point catches :class:`MoominsError`, prints its message (which names the file or
option at fault and what to do) and exits with a non-zero code, without a traceback.
"""

from __future__ import annotations

import sys
from typing import Callable


class MoominsError(Exception):
    """Base class of every user-facing error. ``exit_code`` is what the command line returns."""

    exit_code = 2


class SceneError(MoominsError):
    """Input data (image, masks, camera, BOP files) is missing, unreadable or inconsistent."""


class ConfigError(MoominsError):
    """A configuration value is invalid or names something that does not exist."""


class UnknownNameError(ConfigError, KeyError):
    """A registry lookup for a name nobody registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class BackendUnavailableError(MoominsError):
    """A backend exists but cannot run here (no CUDA, no compiler, package not installed)."""


def run_command(body: Callable[[], int]) -> int:
    """Run a command line's ``body`` and return its exit code; a :class:`MoominsError` becomes its
    one ``error: ...`` line on stderr and its ``exit_code``, Ctrl-C the line ``interrupted`` and 130
    (the shell's code for SIGINT). Every entry point of the package ends this way."""
    try:
        return body()
    except MoominsError as error:
        print(f"error: {error}", file=sys.stderr)
        return error.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
