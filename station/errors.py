"""The one exception type for errors a user can cause."""


class ScenarioError(Exception):
    """Bad user input: a one-line message naming the file, the key and what was expected.

    The CLI prints the message and exits with status 2, without a traceback.
    """

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        where = ": ".join(part for part in (path, key) if part)
        super().__init__(f"{where}: {message}" if where else message)
        self.path = path
        self.key = key
