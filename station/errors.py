"""The station's kind of the project's user error (see :mod:`perception.errors`)."""

from perception.errors import UserError, cli_entry

__all__ = ["ScenarioError", "UserError", "cli_entry"]


class ScenarioError(UserError):
    """Bad scenario input: a one-line message naming the file, the key and what was expected.

    The CLI prints the message and exits with status 2, without a traceback.
    """
