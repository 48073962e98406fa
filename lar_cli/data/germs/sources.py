"""Finding GERMS files: SRC arguments, folders searched recursively, and the split of each file."""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from lar_cli.core.errors import LarError, file_error

SPLIT_WORDS = {
    "train": ("train", "training"),
    "val": ("val", "valid", "validation"),
    "test": ("test", "testing"),
}
SUFFIX_FORMAT = {".mat": "mat", ".pickle": "pickle", ".pkl": "pickle"}


@dataclass(frozen=True)
class Source:
    """A SRC argument: a file or a folder, and the split the user gave it (None: its name tells)."""

    path: Path
    split: str | None = None

    def __str__(self) -> str:
        return f"{self.path}:{self.split}" if self.split else str(self.path)


def parse_source(text: str | Path) -> Source:
    """``SRC`` or ``SRC:train`` / ``SRC:val`` / ``SRC:test``.

    Only a last ``:``-part that is exactly a split name is one, so ``C:\\data``, ``run:2/a.mat``
    or ``a.mat:Train`` stay plain paths; a file really named ``a.mat:test`` is ``a.mat:test:test``.
    """
    head, colon, tail = str(text).rpartition(":")
    if colon and head and tail in SPLIT_WORDS:
        return Source(Path(head), tail)
    return Source(Path(text))


def split_of(path: Path, root: Path | None = None) -> str:
    """The split a file belongs to, told by a word in its own name or, failing that, in the
    name of a folder between it and ``root`` (a SRC folder, itself included), nearest first:
    ``train-left.pickle``, ``test.mat``, ``SRC/val/a.mat``. Folders above SRC never count, so a
    path such as ``/home/test/...`` cannot decide a split."""
    folders = []
    if root is not None:
        folder = path.parent
        while True:
            folders.append(folder.name)
            if folder == root or folder == folder.parent:
                break
            folder = folder.parent
    for part in [path.stem, *folders]:
        words = set(re.split(r"[^a-z0-9]+", part.lower()))
        found = [split for split, names in SPLIT_WORDS.items() if words & set(names)]
        if len(found) > 1:
            raise file_error(path, f"name part '{part}' names several splits ({', '.join(found)})")
        if found:
            return found[0]
    raise file_error(
        path,
        "cannot tell its split: put train, val or test in the file name or a SRC folder's name, "
        "or give it (--train SRC, or SRC:train)",
    )


def _files_of(source: Source) -> list[tuple[Path, str]]:
    """The (file, split) pairs of one SRC: a file, or a folder searched recursively. A split
    the user gave applies to every file in the folder; otherwise each file's name tells."""
    path = source.path
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.suffix.lower() in SUFFIX_FORMAT)
        if not files:
            raise file_error(path, "folder holds no .mat, .pickle or .pkl files")
        return [(p, source.split or split_of(p, path)) for p in files]
    if path.is_file():
        if path.suffix.lower() not in SUFFIX_FORMAT:
            raise file_error(path, "not a .mat, .pickle or .pkl file")
        return [(path, source.split or split_of(path))]
    raise file_error(path, "no such file or folder")


def find_sources(sources: Iterable[Source | str | Path]) -> list[tuple[Path, str]]:
    """Expand SRC arguments (``Source``, or text read by :func:`parse_source`) into (file,
    split) pairs. A file reached twice (named, and inside a named folder) is read once, and
    must get one split both times: two splits for one file is an error naming both SRC."""
    given = [s if isinstance(s, Source) else parse_source(s) for s in sources]
    if not given:
        raise LarError("no SRC given: name the GERMS files or folders (before OUT.h5)")
    found: list[tuple[Path, str]] = []
    first: dict[Path, tuple[str, Source]] = {}
    for source in given:
        for path, split in _files_of(source):
            key = path.resolve()
            if key not in first:
                first[key] = split, source
                found.append((path, split))
            elif first[key][0] != split:
                earlier_split, earlier = first[key]
                raise file_error(path, f"is {earlier_split} by SRC {earlier} but {split} by SRC {source}")
    splits = {split for _, split in found}
    for needed in ("train", "test"):
        if needed not in splits:
            raise LarError(
                f"no {needed} source among {', '.join(map(str, given))} (give one "
                f"with --{needed} SRC or SRC:{needed}, or name it with '{needed}' in a file or folder name)"
            )
    return found
