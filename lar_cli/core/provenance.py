"""How every output file records how it was made, and how it is written safely.

Each file lar writes carries ``lar_version``, ``created`` (UTC, ISO 8601), the resolved config
as JSON and the sha256 of its inputs, so a result can always be traced back to its recipe.
Files are written under a temporary name and renamed into place, so an interrupted job never
leaves a half-written file where a finished one is expected.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from lar_cli import __version__
from lar_cli.core.errors import LarError, file_error


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes, read in chunks so large HDF5 files do not fill memory."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def hash_cache_dir() -> Path:
    """Where :func:`sha256_file_cached` keeps what it hashed: ``$LAR_CACHE_DIR/sha256``, else
    ``$XDG_CACHE_HOME/lar/sha256`` (``~/.cache/lar/sha256``)."""
    root = os.environ.get("LAR_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lar"
    return Path(root) / "sha256"


def _stat_key(path: Path) -> str:
    """A name for the file as it is now: its real path, size, inode and modification times."""
    stat = path.stat()
    identity = f"{path.resolve()}\0{stat.st_size}\0{stat.st_dev}\0{stat.st_ino}\0{stat.st_mtime_ns}\0{stat.st_ctime_ns}"
    return hashlib.sha256(identity.encode()).hexdigest()


def sha256_file_cached(path: str | os.PathLike) -> str:
    """:func:`sha256_file` of a large data file, remembered across processes while the file is
    unchanged (same path, size, inode, mtime and ctime, as git's index judges a file).

    Every ``lar train`` and ``lar eval`` records or checks the sha256 of its view-grid file; at
    SUN360's 2.6 GB that is seconds of hashing per process, for every run of a reproduction.
    A file rewritten or touched gets a new key, so it is hashed again; a cache that cannot be
    read or written only costs the hashing.
    """
    path = Path(path)
    entry = hash_cache_dir() / _stat_key(path)
    with contextlib.suppress(OSError):
        digest = entry.read_text(encoding="ascii").strip()
        if len(digest) == 64 and all(c in "0123456789abcdef" for c in digest):
            return digest
    digest = sha256_file(path)
    if entry.name == _stat_key(path):  # unchanged while it was read
        with contextlib.suppress(OSError, LarError):  # atomic_path reports a failed write as LarError
            write_text_atomic(entry, digest)
    return digest


def source_commit() -> str | None:
    """The git commit lar runs from, ``+changes`` when its tracked files differ from it; None
    outside a git checkout (an installed wheel), so results made from a checkout name their code."""
    checkout = Path(__file__).resolve().parents[2]
    if not (checkout / ".git").exists():
        return None
    try:
        head = subprocess.run(
            ["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10
        )
        dirty = subprocess.run(["git", "-C", str(checkout), "diff", "--quiet", "HEAD", "--", "lar_cli"], timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+changes" if dirty.returncode else "")


def utc_now() -> str:
    """The current time as an ISO 8601 UTC string (seconds precision)."""
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def provenance(config: dict[str, Any], inputs: dict[str, str] | None = None) -> dict[str, str]:
    """The attributes every output records: version, creation time, config, input hashes."""
    return {
        "lar_version": __version__,
        "created": utc_now(),
        "config": json.dumps(config, sort_keys=True, default=str),
        "inputs_sha256": json.dumps(inputs or {}, sort_keys=True),
    }


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary sibling path; rename it onto ``path`` only if the block succeeds.

    A crash or Ctrl-C inside the block leaves any existing ``path`` untouched and removes the
    partial temporary file. A write that fails (no permission, a full disk) is a one-line error
    naming ``path``, not its temporary name; an input that fails to read names itself.
    """
    final = Path(path)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        os.replace(tmp, final)
    except OSError as exc:
        if exc.filename is not None and str(exc.filename) not in {str(tmp), str(final), str(final.parent)}:
            raise
        raise file_error(final, f"cannot be written ({exc.strerror or exc})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def make_folder(path: Path, what: str) -> None:
    """Make the folder ``path`` (and its parents) if missing, or one line saying why not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise file_error(path, f"cannot be made {what} ({exc.strerror})") from None


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write a small text file (JSON, Markdown, LaTeX) via a temporary name and a rename."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """A JSON file's value; a missing or malformed file is a one-line error naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise file_error(path, "no such file") from None
    except json.JSONDecodeError as exc:
        raise file_error(path, f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
