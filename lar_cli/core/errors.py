"""The one exception type the CLI turns into a one-line message.

Library code raises :class:`LarError` for anything a user can fix (a bad file, a bad option);
the CLI prints ``lar: error: <message>`` and exits with status 2 instead of a traceback.
"""


class LarError(Exception):
    """A problem with the user's input, explained in one line."""


def file_error(path: object, problem: str) -> LarError:
    """Build an error that names the offending file first, the way every message should."""
    return LarError(f"{path}: {problem}")
