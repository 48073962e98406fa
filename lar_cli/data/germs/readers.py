"""The three GERMS readers (MATLAB v5, MATLAB v7.3, the authors' pickle) and the first pass.

Every reader hands back the small per-frame arrays at once and the feature matrix only as an
opener, so :func:`read_frames` can check a file whole while its features stay on disk until the
second pass (lar_cli/data/germs/binning.py) asks for the rows the grid keeps.
"""

from __future__ import annotations

import contextlib
import functools
import pickle
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import h5py
import numpy as np
import scipy.io

from lar_cli.core.errors import file_error
from lar_cli.data.germs.config import GermsConfig
from lar_cli.data.germs.sources import SUFFIX_FORMAT
from lar_cli.data.germs.validation import check_labels, check_tracks, per_frame_vector, whole_numbers

MAT_KEYS = ("data", "joints", "labels", "track")
DEFAULT_LABEL_BASE = {"mat": 1, "pickle": 0}
_READ_BLOCK_BYTES = 64 << 20  # how much of a v7.3 feature matrix one read may pull in

RowReader = Callable[[np.ndarray], np.ndarray]


class _Raw(NamedTuple):
    """What a format reader hands back before any checking."""

    small: dict[str, np.ndarray]  # joints, labels, track as stored
    names: list[str | None] | None
    data_shape: tuple[int, ...]
    prefer_rows: bool  # the format's own layout, used when N == F leaves it open
    open_matrix: Callable[[], AbstractContextManager[Any]]


@dataclass
class FrameFile:
    """One source file after the first pass: per-frame metadata and a lazy feature reader."""

    path: Path
    split: str
    file_format: str  # "mat" or "pickle"
    joints_deg: np.ndarray  # (N,) float64
    labels: np.ndarray  # (N,) int64 as stored in the file
    track: np.ndarray  # (N,) int64
    names: list[str] | None  # class name of stored label ``label_base + k`` at index k
    label_base: int
    feature_dim: int
    read_rows: RowReader  # sorted unique frame indices -> (n, F) float32


def _rows_first(shape: tuple[int, ...], n: int, prefer_rows: bool, path: Path) -> bool:
    """Whether frames run along the rows of ``data``. MATLAB v7.3 files store a MATLAB (N, F)
    matrix transposed, as (F, N); we accept either layout but need one axis to match N."""
    if len(shape) != 2:
        raise file_error(path, f"data: shape {tuple(shape)}, expected a 2-D (frames, features) matrix")
    candidates = [axis for axis in (0, 1) if shape[axis] == n]
    if not candidates:
        raise file_error(path, f"data: shape {tuple(shape)} has no axis of {n} frames (the labels' length)")
    return (0 if prefer_rows else 1) in candidates if len(candidates) > 1 else candidates[0] == 0


def _read_rows(
    open_matrix: Callable[[], AbstractContextManager[Any]], rows_first: bool, feature_dim: int, rows: np.ndarray
) -> np.ndarray:
    """The feature vectors of frames ``rows`` (sorted, unique) as float32, read in blocks of
    neighbouring frames so an HDF5 matrix is read sequentially rather than frame by frame."""
    out = np.empty((len(rows), feature_dim), dtype=np.float32)
    block = max(1, _READ_BLOCK_BYTES // (4 * feature_dim))
    with open_matrix() as matrix:
        for b in np.unique(rows // block):
            lo, hi = int(b) * block, (int(b) + 1) * block
            mask = (rows >= lo) & (rows < hi)
            wanted = rows[mask] - lo
            if rows_first:
                out[mask] = np.asarray(matrix[lo:hi])[wanted]
            else:
                out[mask] = np.asarray(matrix[:, lo:hi])[:, wanted].T
    return out


def _loadmat(path: Path, keys: list[str]) -> dict[str, Any]:
    try:
        return scipy.io.loadmat(path, variable_names=keys)
    except Exception as exc:  # scipy raises many types for a damaged file
        raise file_error(path, f"not a readable MATLAB file ({exc.__class__.__name__}: {exc})") from None


@contextlib.contextmanager
def _v5_matrix(path: Path):
    yield _loadmat(path, ["data"])["data"]


@contextlib.contextmanager
def _v73_matrix(path: Path):
    with h5py.File(path, "r") as handle:
        yield handle["data"]


def _mat_strings(value: Any) -> list[str]:
    """Strings from a scipy-loaded cellstr (object array of 1-element arrays) or char matrix."""
    out = []
    for item in np.asarray(value).ravel():
        while isinstance(item, np.ndarray):
            item = item.ravel()[0] if item.size else ""
        out.append(str(item).rstrip())
    return out


def _h5_chars(dset: h5py.Dataset) -> str:
    if dset.attrs.get("MATLAB_empty", 0):
        return ""
    return "".join(chr(int(c)) for c in np.asarray(dset[()]).ravel())


def _h5_strings(handle: h5py.File, dset: h5py.Dataset) -> list[str]:
    """Strings from a MATLAB v7.3 cellstr (references to uint16 char arrays) or char matrix."""
    if dset.dtype == h5py.ref_dtype:
        return [_h5_chars(handle[ref]) for ref in np.asarray(dset[()]).ravel()]
    chars = np.asarray(dset[()])
    if chars.ndim == 1:
        chars = chars[:, None]
    return ["".join(chr(int(c)) for c in column).rstrip() for column in chars.T]


def _read_mat(path: Path) -> _Raw:
    """The small arrays, names, data shape, preferred layout and matrix opener of a MAT file."""
    if h5py.is_hdf5(path):
        try:
            handle = h5py.File(path, "r")
        except OSError as exc:
            raise file_error(path, f"not a readable MATLAB v7.3 file ({exc})") from None
        with handle:
            _require_keys(path, {k for k in handle.keys() if isinstance(handle[k], h5py.Dataset)})
            small = {key: np.asarray(handle[key][()]) for key in MAT_KEYS[1:]}
            names = _h5_strings(handle, handle["names"]) if "names" in handle else None
            shape = tuple(handle["data"].shape)
        return _Raw(small, names, shape, False, lambda: _v73_matrix(path))
    try:
        listing = {name: shape for name, shape, _ in scipy.io.whosmat(path)}
    except Exception as exc:
        raise file_error(path, f"not a readable MATLAB file ({exc.__class__.__name__}: {exc})") from None
    _require_keys(path, set(listing))
    loaded = _loadmat(path, [*MAT_KEYS[1:], "names"])
    small = {key: np.asarray(loaded[key]) for key in MAT_KEYS[1:]}
    names = _mat_strings(loaded["names"]) if "names" in loaded else None
    return _Raw(small, names, tuple(listing["data"]), True, lambda: _v5_matrix(path))


def _require_keys(path: Path, present: set[str]) -> None:
    missing = [key for key in MAT_KEYS if key not in present]
    if missing:
        raise file_error(path, f"missing key(s) {', '.join(missing)} (a GERMS MAT file holds {', '.join(MAT_KEYS)})")


def _pickle_names(value: Any, base: int, path: Path) -> list[str | None]:
    """Object names from the pickle's 5th element: a dict name -> label (the GERMS authors'
    ``obj2label``) or a sequence of names indexed by ``label - base``."""
    if isinstance(value, dict):
        by_label: dict[int, str] = {}
        for name, label in value.items():
            by_label[int(label) - base] = str(name)
        if not by_label:
            return []
        if min(by_label) < 0:
            raise file_error(
                path, f"object-name dict maps to label {min(by_label) + base}, below the label base {base}"
            )
        return [by_label.get(k) for k in range(max(by_label) + 1)]
    if isinstance(value, (list, tuple, np.ndarray)):
        return [str(v) for v in np.asarray(value, dtype=object).ravel()]
    raise file_error(path, f"5th element is a {type(value).__name__}, expected object names (dict or list)")


def _read_pickle(path: Path, allow: bool, base: int) -> _Raw:
    """The pickle layout of the GERMS authors' code: (features, joints, labels, tracks[, names])."""
    if not allow:
        raise file_error(
            path, "is a pickle, and unpickling can run arbitrary code; pass --allow-pickle if you trust it"
        )
    try:
        with open(path, "rb") as handle:
            obj = pickle.load(handle, encoding="latin1")  # the authors' pickles come from Python 2
    except Exception as exc:
        raise file_error(path, f"not a readable pickle ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(obj, (tuple, list)) or len(obj) not in (4, 5):
        raise file_error(path, "expected a tuple (features, joints, labels, tracks[, object names])")
    try:
        data = np.asarray(obj[0], dtype=np.float32)
    except (TypeError, ValueError):
        raise file_error(path, "features (1st element) are not a numeric matrix") from None
    small = dict(zip(MAT_KEYS[1:], (np.asarray(v) for v in obj[1:4])))
    names = _pickle_names(obj[4], base, path) if len(obj) == 5 else None
    return _Raw(small, names, data.shape, True, lambda: contextlib.nullcontext(data))


def read_frames(path: Path, split: str, config: GermsConfig) -> FrameFile:
    """First pass over one source: read and check everything but the feature matrix."""
    file_format = SUFFIX_FORMAT[path.suffix.lower()]
    base = DEFAULT_LABEL_BASE[file_format] if config.label_base == "auto" else int(config.label_base)
    raw = _read_mat(path) if file_format == "mat" else _read_pickle(path, config.allow_pickle, base)
    small, names = raw.small, raw.names
    joints, labels, track = (per_frame_vector(path, key, small[key]) for key in MAT_KEYS[1:])
    lengths = {"joints": joints.size, "labels": labels.size, "track": track.size}
    if len(set(lengths.values())) > 1:
        raise file_error(path, "lengths disagree: " + ", ".join(f"{k} {v}" for k, v in lengths.items()))
    if labels.size == 0:
        raise file_error(path, "holds no frames")
    if not np.isfinite(joints).all():
        raise file_error(path, f"joints: frame {np.argmax(~np.isfinite(joints))} is NaN or inf")
    labels, track = whole_numbers(path, "labels", labels), whole_numbers(path, "track", track)
    rows_first = _rows_first(raw.data_shape, labels.size, raw.prefer_rows, path)
    check_labels(path, labels, base, names)
    check_tracks(path, labels, track)
    feature_dim = int(raw.data_shape[1] if rows_first else raw.data_shape[0])
    return FrameFile(
        path=path,
        split=split,
        file_format=file_format,
        joints_deg=joints.astype(np.float64) * config.degrees_per_unit,
        labels=labels,
        track=track,
        names=names,
        label_base=base,
        feature_dim=feature_dim,
        read_rows=functools.partial(_read_rows, raw.open_matrix, rows_first, feature_dim),
    )
