"""Classes and angles across the whole dataset, then each video binned by joint angle.

The class list and the K angle bins come from every file's small arrays (the first pass), so
all videos share one grid; only then is each file's feature matrix read, and only the rows the
grid keeps (:func:`videos_of`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lar_cli.core.errors import LarError, file_error
from lar_cli.data.germs.config import GermsConfig
from lar_cli.data.germs.readers import FrameFile

FLOAT16_MAX = float(np.finfo(np.float16).max)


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


@dataclass
class Video:
    id: str
    label: int
    split: str
    feats: np.ndarray  # (K, F) float16, zeros where invalid
    valid: np.ndarray  # (K,) bool


def videos_of(f: FrameFile, classes: np.ndarray, bins: AngleBins) -> list[Video]:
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
        videos.append(Video(f"{f.path}:{track}", label, f.split, grid, valid))
    return videos
