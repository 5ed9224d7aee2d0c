"""The project's one error type for bad user input, and the CLI wrapper that reports it.

Every package may raise :class:`UserError` (station's ``ScenarioError`` and
perception's ``PerceptionError`` are kinds of it). Every command line entry
point is wrapped in :func:`cli_entry`, which prints the message as one line and
returns exit status 2, without a traceback. A reader that closes standard output
early (``| head``) ends the command quietly with the shell's SIGPIPE status, 141.
"""

import functools
import os
import sys
from collections.abc import Callable

USER_ERROR_EXIT_STATUS = 2
BROKEN_PIPE_EXIT_STATUS = 128 + 13  # What a shell reports for a command ended by SIGPIPE.


class UserError(Exception):
    """Bad user input: a one-line message naming the file, the key and what was expected."""

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        where = ": ".join(part for part in (path, key) if part)
        super().__init__(f"{where}: {message}" if where else message)
        self.message = message
        self.path = path
        self.key = key


class PerceptionError(UserError, ValueError):
    """Bad user input to perception (a weights file, a dataset, an image): names the file."""


def cli_entry(main: Callable[..., int]) -> Callable[..., int]:
    """Wraps a CLI ``main``: a :class:`UserError` prints ``error: ...`` and returns 2; a
    closed standard output returns 141 without a traceback."""

    @functools.wraps(main)
    def wrapped(*args, **kwargs) -> int:
        try:
            return main(*args, **kwargs)
        except UserError as error:
            print(f"error: {error}", file=sys.stderr)
            return USER_ERROR_EXIT_STATUS
        except BrokenPipeError:
            # Python flushes stdout again at exit; point it at /dev/null so that flush
            # cannot fail and print a second traceback.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
            return BROKEN_PIPE_EXIT_STATUS

    return wrapped
