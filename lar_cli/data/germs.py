"""GERMS (Malmir et al., BMVC 2015) per-frame features turned into 1 x K view grids.

GERMS films a robot hand turning a toy about one axis; every frame comes with the hand's joint
angle, a label and a track (video) id, and the authors supply one feature vector per frame. The
active-recognition setting needs, per video, one view per discrete pose, so each video becomes
one instance whose frames are binned by joint angle into K positions along the azimuth axis of
the view-grid format (docs/germs.md states every rule made here and why).

Reading is two passes: first the small per-frame arrays of every file (joints, labels, tracks,
names), so the class list and the angle bins are known for the whole dataset; then, file by
file, only the feature rows that land in the grid, so a 4096-d release never sits in memory
whole more than one file at a time.
"""

from __future__ import annotations

import contextlib
import functools
import pickle
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, ContextManager, Iterable, NamedTuple

import h5py
import numpy as np
import scipy.io

from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta, write_viewgrid
from lar_cli.env import axis_motions
from lar_cli.errors import LarError, file_error
from lar_cli.progress import progress
from lar_cli.provenance import provenance, sha256_file

MAT_KEYS = ("data", "joints", "labels", "track")
SPLIT_WORDS = {
    "train": ("train", "training"),
    "val": ("val", "valid", "validation"),
    "test": ("test", "testing"),
}
SUFFIX_KIND = {".mat": "mat", ".pickle": "pickle", ".pkl": "pickle"}
DEFAULT_LABEL_BASE = {"mat": 1, "pickle": 0}
FLOAT16_MAX = float(np.finfo(np.float16).max)
_READ_BLOCK_BYTES = 64 << 20  # how much of a v7.3 feature matrix one read may pull in

RowReader = Callable[[np.ndarray], np.ndarray]


class _Raw(NamedTuple):
    """What a format reader hands back before any checking."""

    small: dict[str, np.ndarray]  # joints, labels, track as stored
    names: list[str | None] | None
    data_shape: tuple[int, ...]
    prefer_rows: bool  # the format's own layout, used when N == F leaves it open
    open_matrix: Callable[[], ContextManager[Any]]


@dataclass(frozen=True)
class GermsConfig:
    """Every choice ``lar prepare germs`` makes; recorded verbatim in the output's provenance."""

    bins: int = 12
    val_videos: int | None = None  # per object; None: 1, or 0 when a val source is given
    seed: int = 0
    label_base: str = "auto"  # "auto" (1 for .mat, 0 for pickle), "0" or "1"
    allow_pickle: bool = False
    degrees_per_unit: float = 1.0  # joint units -> degrees (raw servo counts need a factor)
    wrap: str = "auto"  # "auto" (only a full circle wraps), "yes" or "no"
    max_step: int = 3
    default_T: int = 3
    dataset: str = "germs"  # the name recorded in the file and shown in results tables


@dataclass
class FrameFile:
    """One source file after the first pass: per-frame metadata and a lazy feature reader."""

    path: Path
    split: str
    kind: str
    joints_deg: np.ndarray  # (N,) float64
    labels: np.ndarray  # (N,) int64 as stored in the file
    track: np.ndarray  # (N,) int64
    names: list[str] | None  # class name of stored label ``label_base + k`` at index k
    label_base: int
    feature_dim: int
    read_rows: RowReader  # sorted unique frame indices -> (n, F) float32


@dataclass(frozen=True)
class AngleBins:
    """K equal bins over the dataset's angle range (or the whole circle) and their centres."""

    origin_deg: float
    span_deg: float
    bins: int
    wrap: bool
    full_circle: bool

    @property
    def width_deg(self) -> float:
        return self.span_deg / self.bins

    @property
    def centers_deg(self) -> np.ndarray:
        return self.origin_deg + (np.arange(self.bins) + 0.5) * self.width_deg


@dataclass
class GermsSummary:
    """What was written, for the CLI's closing line and for callers such as ``lar reproduce``."""

    out_path: Path
    sizes: dict[str, int]
    classes: int
    bins: AngleBins
    filled_fraction: float
    extra: dict[str, Any] = field(default_factory=dict)


# -------------------------------------------------------------------------------- finding files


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
        path, "cannot tell its split: put train, val or test in the file name or a SRC folder's name, "
        "or give it (--train SRC, or SRC:train)"
    )


def _files_of(source: Source) -> list[tuple[Path, str]]:
    """The (file, split) pairs of one SRC: a file, or a folder searched recursively. A split
    the user gave applies to every file in the folder; otherwise each file's name tells."""
    path = source.path
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.suffix.lower() in SUFFIX_KIND)
        if not files:
            raise file_error(path, "folder holds no .mat, .pickle or .pkl files")
        return [(p, source.split or split_of(p, path)) for p in files]
    if path.is_file():
        if path.suffix.lower() not in SUFFIX_KIND:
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


# ------------------------------------------------------------------------------------ reading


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
    open_matrix: Callable[[], ContextManager[Any]], rows_first: bool, feature_dim: int, rows: np.ndarray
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
        raise file_error(
            path, f"missing key(s) {', '.join(missing)} (a GERMS MAT file holds {', '.join(MAT_KEYS)})"
        )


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


# --------------------------------------------------------------------------------- validation


def _vector(path: Path, key: str, value: np.ndarray) -> np.ndarray:
    """A per-frame array as 1-D; (N,), (N,1) and (1,N) all count as one value per frame."""
    value = np.atleast_1d(value)
    if value.size and value.size != max(value.shape):
        raise file_error(path, f"{key}: shape {value.shape}, expected one value per frame")
    if not np.issubdtype(value.dtype, np.number) or np.iscomplexobj(value):
        raise file_error(path, f"{key}: not real numbers ({value.dtype})")
    return value.ravel()


def _integers(path: Path, key: str, value: np.ndarray) -> np.ndarray:
    if not np.isfinite(value).all() or (value != np.round(value)).any():
        raise file_error(path, f"{key}: not all whole numbers")
    return value.astype(np.int64)


def _check_tracks(path: Path, labels: np.ndarray, track: np.ndarray) -> None:
    """Every video needs two frames or more (one frame is no turntable) and one object."""
    ids, inverse, counts = np.unique(track, return_inverse=True, return_counts=True)
    if (counts < 2).any():
        raise file_error(path, f"track {ids[np.argmax(counts < 2)]} has only one frame")
    lo = np.full(len(ids), np.iinfo(np.int64).max)
    hi = np.full(len(ids), np.iinfo(np.int64).min)
    np.minimum.at(lo, inverse, labels)
    np.maximum.at(hi, inverse, labels)
    if (lo != hi).any():
        bad = np.argmax(lo != hi)
        raise file_error(path, f"track {ids[bad]} mixes labels {lo[bad]} and {hi[bad]}")


def _check_labels(path: Path, labels: np.ndarray, base: int, names: list[str | None] | None) -> None:
    if labels.min() < base:
        raise file_error(path, f"label {labels.min()} is below the label base {base} (see --label-base)")
    if names is None:
        return
    present = [n for n in names if n is not None]
    if len(set(present)) != len(present):
        raise file_error(path, "object names repeat")
    if labels.max() - base >= len(names):
        raise file_error(
            path, f"label {labels.max()} is beyond the {len(present)} object names (label base {base})"
        )
    unnamed = [int(k) + base for k in np.unique(labels - base) if names[k] is None]
    if unnamed:
        raise file_error(path, f"label {unnamed[0]} has no object name")


def read_frames(path: Path, split: str, config: GermsConfig) -> FrameFile:
    """First pass over one source: read and check everything but the feature matrix."""
    kind = SUFFIX_KIND[path.suffix.lower()]
    base = DEFAULT_LABEL_BASE[kind] if config.label_base == "auto" else int(config.label_base)
    raw = _read_mat(path) if kind == "mat" else _read_pickle(path, config.allow_pickle, base)
    small, names = raw.small, raw.names
    joints, labels, track = (_vector(path, key, small[key]) for key in MAT_KEYS[1:])
    lengths = {"joints": joints.size, "labels": labels.size, "track": track.size}
    if len(set(lengths.values())) > 1:
        raise file_error(path, "lengths disagree: " + ", ".join(f"{k} {v}" for k, v in lengths.items()))
    if labels.size == 0:
        raise file_error(path, "holds no frames")
    if not np.isfinite(joints).all():
        raise file_error(path, f"joints: frame {np.argmax(~np.isfinite(joints))} is NaN or inf")
    labels, track = _integers(path, "labels", labels), _integers(path, "track", track)
    rows_first = _rows_first(raw.data_shape, labels.size, raw.prefer_rows, path)
    _check_labels(path, labels, base, names)
    _check_tracks(path, labels, track)
    feature_dim = int(raw.data_shape[1] if rows_first else raw.data_shape[0])
    return FrameFile(
        path=path,
        split=split,
        kind=kind,
        joints_deg=joints.astype(np.float64) * config.degrees_per_unit,
        labels=labels,
        track=track,
        names=names,
        label_base=base,
        feature_dim=feature_dim,
        read_rows=functools.partial(_read_rows, raw.open_matrix, rows_first, feature_dim),
    )


# ----------------------------------------------------------------------------- classes, angles


def class_table(files: list[FrameFile]) -> tuple[list[str], list[np.ndarray]]:
    """The dataset's class list and each file's per-frame class index.

    With names in every file, classes are matched by name, in order of first appearance (train
    files first), because the authors' files need not number objects alike (their code remaps
    test labels through the train file's name table). With names in none, class k is stored
    label ``base + k`` and is called ``object_<k>``. Names in only some files is ambiguous.
    """
    named = [f for f in files if f.names is not None]
    if named and len(named) != len(files):
        unnamed = next(f for f in files if f.names is None)
        raise file_error(
            unnamed.path, f"has no object names but {named[0].path} has; give names in every file or in none"
        )
    if not named:
        count = max(int((f.labels - f.label_base).max()) for f in files) + 1
        return [f"object_{k}" for k in range(count)], [f.labels - f.label_base for f in files]
    classes: list[str] = []
    index: dict[str, int] = {}
    per_file = []
    for f in files:
        for name in f.names:
            if name is not None and name not in index:
                index[name] = len(classes)
                classes.append(name)
        mapping = np.array([-1 if name is None else index[name] for name in f.names], dtype=np.int64)
        per_file.append(mapping[f.labels - f.label_base])
    return classes, per_file


def angle_bins(files: list[FrameFile], config: GermsConfig) -> AngleBins:
    """K equal bins over the angles seen in the whole dataset, so every video shares one grid.

    When the angles cover the full circle (the gap left is under one bin of 360/K) the bins
    split 360 degrees and the axis wraps; otherwise they split [min, max] and the axis wraps
    only if asked (``wrap="yes"``, which is how the GERMS authors' code treats a rotation).
    """
    angles = np.concatenate([f.joints_deg for f in files])
    lo, hi = float(angles.min()), float(angles.max())
    if hi <= lo:
        raise LarError(f"joint angles never change (all {lo:g}) in {', '.join(str(f.path) for f in files)}")
    full = hi - lo >= 360.0 - 360.0 / config.bins
    wrap = {"auto": full, "yes": True, "no": False}[config.wrap]
    return AngleBins(lo, 360.0 if full else hi - lo, config.bins, wrap, full)


def bin_video(angles_deg: np.ndarray, bins: AngleBins) -> np.ndarray:
    """For each bin, the index of the video's frame nearest the bin's centre among the frames
    that fall in that bin, or -1 when the video never entered it (the position is invalid)."""
    rel = angles_deg - bins.origin_deg
    if bins.full_circle:
        rel = np.mod(rel, 360.0)
    which = np.clip(np.floor(rel / bins.width_deg).astype(np.int64), 0, bins.bins - 1)
    distance = np.abs(rel - (which + 0.5) * bins.width_deg)
    order = np.lexsort((np.arange(rel.size), distance, which))  # by bin, nearest, earliest
    present, first = np.unique(which[order], return_index=True)
    rows = np.full(bins.bins, -1, dtype=np.int64)
    rows[present] = order[first]
    return rows


# ---------------------------------------------------------------------------------- instances


@dataclass
class _Video:
    id: str
    label: int
    split: str
    feats: np.ndarray  # (K, F) float16, zeros where invalid
    valid: np.ndarray  # (K,) bool


def _videos_of(f: FrameFile, classes: np.ndarray, bins: AngleBins) -> list[_Video]:
    """Second pass over one file: bin each track, then read just the frames the grid keeps."""
    order = np.argsort(f.track, kind="stable")
    tracks, starts = np.unique(f.track[order], return_index=True)
    groups = np.split(order, starts[1:])
    chosen = []  # per track: the file row held by each position, -1 where invalid
    for frames in groups:
        local = bin_video(f.joints_deg[frames], bins)
        chosen.append(np.where(local >= 0, frames[local], -1))
    needed = np.unique(np.concatenate(chosen))
    needed = needed[needed >= 0]
    try:
        feats = f.read_rows(needed)
    except (TypeError, ValueError) as exc:  # a cell, struct or string array where numbers belong
        raise file_error(f.path, f"data: not a numeric matrix ({exc})") from None
    bad = ~np.isfinite(feats).all(axis=1)
    if bad.any():
        raise file_error(f.path, f"data: frame {needed[np.argmax(bad)]} holds NaN or inf")
    if np.abs(feats).max(initial=0.0) > FLOAT16_MAX:
        raise file_error(f.path, f"data: values beyond {FLOAT16_MAX:g} do not fit the float16 view grid")
    videos = []
    for track, rows in zip(tracks, chosen):
        valid = rows >= 0
        grid = np.zeros((bins.bins, f.feature_dim), dtype=np.float16)
        grid[valid] = feats[np.searchsorted(needed, rows[valid])]
        label = int(classes[rows[valid][0]])
        videos.append(_Video(f"{f.path}:{track}", label, f.split, grid, valid))
    return videos


def assign_val(videos: list[_Video], per_object: int, seed: int) -> None:
    """Move ``per_object`` train videos of every object to val, chosen with ``seed``; an object
    always keeps at least one train video, so it may give fewer."""
    rng = np.random.default_rng(seed)
    train = [v for v in videos if v.split == "train"]
    for label in sorted({v.label for v in train}):
        members = [v for v in train if v.label == label]
        take = min(per_object, len(members) - 1)
        for i in rng.choice(len(members), size=take, replace=False):
            members[int(i)].split = "val"


def _split_data(videos: list[_Video], split: str, bins: int, feature_dim: int) -> SplitData:
    chosen = [v for v in videos if v.split == split]
    if not chosen:
        return SplitData(
            feats=np.zeros((0, 1, bins, feature_dim), np.float16),
            labs=np.zeros(0, np.int64), ids=[], valid=np.zeros((0, 1, bins), bool),
        )
    return SplitData(
        feats=np.stack([v.feats for v in chosen])[:, None],
        labs=np.array([v.label for v in chosen], dtype=np.int64),
        ids=[v.id for v in chosen],
        valid=np.stack([v.valid for v in chosen])[:, None],
    )


# ------------------------------------------------------------------------------------- driver


def check_config(config: GermsConfig) -> None:
    """Reject option values that cannot describe a GERMS grid, before any file is read."""
    if config.bins < 2:
        raise LarError(f"--bins must be at least 2 (got {config.bins})")
    if not 1 <= config.max_step < config.bins:
        raise LarError(f"--max-step must be between 1 and bins-1={config.bins - 1} (got {config.max_step})")
    if config.val_videos is not None and config.val_videos < 0:
        raise LarError(f"--val-videos must be 0 or more (got {config.val_videos})")
    if not (np.isfinite(config.degrees_per_unit) and config.degrees_per_unit > 0):
        raise LarError(f"--degrees-per-unit must be a positive number (got {config.degrees_per_unit})")
    if config.label_base not in ("auto", "0", "1"):
        raise LarError(f"--label-base must be auto, 0 or 1 (got {config.label_base})")
    if config.wrap not in ("auto", "yes", "no"):
        raise LarError(f"--wrap must be auto, yes or no (got {config.wrap})")
    if config.default_T < 1:
        raise LarError(f"default_T must be at least 1 (got {config.default_T})")


def _val_per_object(config: GermsConfig, has_val_source: bool) -> int:
    if not has_val_source:
        return 1 if config.val_videos is None else config.val_videos
    if config.val_videos:
        raise LarError("a val source was given, so --val-videos cannot also take val videos from train")
    return 0


def read_sources(sources: list[Source | str | Path], config: GermsConfig) -> list[FrameFile]:
    """First pass over every source, train files first, each checked and of one feature size."""
    order = ("train", "val", "test")
    located = sorted(find_sources(sources), key=lambda item: (order.index(item[1]), str(item[0])))
    files = [read_frames(path, split, config) for path, split in located]
    odd = [f for f in files if f.feature_dim != files[0].feature_dim]
    if odd:
        raise file_error(
            odd[0].path, f"features are {odd[0].feature_dim}-d but {files[0].path} has {files[0].feature_dim}-d"
        )
    return files


def _meta(files: list[FrameFile], classes: list[str], bins: AngleBins, config: GermsConfig,
          sources: list[Source | str | Path], extra: dict[str, Any]) -> ViewGridMeta:
    return ViewGridMeta(
        dataset=config.dataset,
        grid=GridSpec((0.0,), tuple(float(c) for c in bins.centers_deg), False, bins.wrap),
        classes=classes,
        feature_dim=files[0].feature_dim,
        motions=axis_motions(config.max_step),
        default_T=config.default_T,
        proprio_axis="azimuth",
        backbone="supplied",
        provenance=provenance(
            {**asdict(config), "sources": [str(s) for s in sources]},
            {str(f.path): sha256_file(f.path) for f in files},
        ),
        extra=extra,
    )


def prepare_germs(
    sources: Iterable[Source | str | Path],
    out_path: str | Path,
    config: GermsConfig = GermsConfig(),
    quiet: bool = False,
) -> GermsSummary:
    """Build a GERMS view-grid file from release files or folders (see docs/germs.md); a
    source's split is its ``Source.split``, a ``:split`` suffix, or a word in its name."""
    check_config(config)
    sources = list(sources)
    files = read_sources(sources, config)
    val_per_object = _val_per_object(config, any(f.split == "val" for f in files))
    classes, per_file = class_table(files)
    bins = angle_bins(files, config)
    videos: list[_Video] = []
    for f, labels in progress(list(zip(files, per_file)), total=len(files), desc="germs files", quiet=quiet):
        videos += _videos_of(f, labels, bins)
    assign_val(videos, val_per_object, config.seed)
    splits = {s: _split_data(videos, s, bins.bins, files[0].feature_dim) for s in ("train", "val", "test")}
    filled = float(np.mean([v.valid.mean() for v in videos]))
    extra = {
        "angle_origin_deg": bins.origin_deg,
        "angle_span_deg": bins.span_deg,
        "bin_width_deg": bins.width_deg,
        "full_circle": bins.full_circle,
        "degrees_per_unit": config.degrees_per_unit,
        "val_videos_per_object": val_per_object,
        "filled_fraction": round(filled, 4),
        "sources": {str(f.path): f"{f.split} ({f.kind}, label base {f.label_base})" for f in files},
    }
    write_viewgrid(out_path, _meta(files, classes, bins, config, sources, extra), splits)
    sizes = {split: len(data) for split, data in splits.items()}
    return GermsSummary(Path(out_path), sizes, len(classes), bins, filled, extra)
