"""Progress bars that stay quiet when nobody is watching.

Every long loop in lar goes through :func:`progress`, so ``--quiet`` and non-terminal output
(CI logs, pipes, SLURM) are handled in one place.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress_enabled(quiet: bool) -> bool:
    """Bars only for an interactive terminal and only when not asked to be quiet."""
    return not quiet and sys.stderr.isatty()


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "", quiet: bool = False) -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar (or not, see :func:`progress_enabled`)."""
    return iter(tqdm(iterable, total=total, desc=desc, disable=not progress_enabled(quiet), leave=False))


def note(message: str, quiet: bool = False) -> None:
    """One line of news for the user on stderr (through tqdm, so a bar in progress is not torn)."""
    if not quiet:
        tqdm.write(message, file=sys.stderr)
