"""The one exception type the CLI turns into a one-line message, and what such messages share.

Library code raises :class:`LarError` for anything a user can fix (a bad file, a bad option);
the CLI prints ``Error: <message>`` and exits with status 2 instead of a traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class LarError(Exception):
    """A problem with the user's input, explained in one line."""


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the choice closest to a mistyped ``word``, or '' for none close."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def one_line(exc: BaseException, *, first: bool = False, limit: int | None = None) -> str:
    """An exception's message in one line: its last line (where a traceback's text, such as a
    SLURM job's, names the error), or with ``first`` its first (where the reason comes before
    the details); its class name when it says nothing; at most ``limit`` characters."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    line = (lines[0] if first else lines[-1]) if lines else type(exc).__name__
    return line[:limit]


def file_error(path: object, problem: str) -> LarError:
    """Build an error that names the offending file first, the way every message should."""
    return LarError(f"{path}: {problem}")
