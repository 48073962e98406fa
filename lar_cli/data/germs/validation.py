"""Checks on the per-frame arrays of one GERMS file, whatever format it came in."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lar_cli.core.errors import file_error


def per_frame_vector(path: Path, key: str, value: np.ndarray) -> np.ndarray:
    """A per-frame array as 1-D; (N,), (N,1) and (1,N) all count as one value per frame."""
    value = np.atleast_1d(value)
    if value.size and value.size != max(value.shape):
        raise file_error(path, f"{key}: shape {value.shape}, expected one value per frame")
    if not np.issubdtype(value.dtype, np.number) or np.iscomplexobj(value):
        raise file_error(path, f"{key}: not real numbers ({value.dtype})")
    return value.ravel()


def whole_numbers(path: Path, key: str, value: np.ndarray) -> np.ndarray:
    if not np.isfinite(value).all() or (value != np.round(value)).any():
        raise file_error(path, f"{key}: not all whole numbers")
    return value.astype(np.int64)


def check_tracks(path: Path, labels: np.ndarray, track: np.ndarray) -> None:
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


def check_labels(path: Path, labels: np.ndarray, base: int, names: list[str | None] | None) -> None:
    if labels.min() < base:
        raise file_error(path, f"label {labels.min()} is below the label base {base} (see --label-base)")
    if names is None:
        return
    present = [n for n in names if n is not None]
    if len(set(present)) != len(present):
        raise file_error(path, "object names repeat")
    if labels.max() - base >= len(names):
        raise file_error(path, f"label {labels.max()} is beyond the {len(present)} object names (label base {base})")
    unnamed = [int(k) + base for k in np.unique(labels - base) if names[k] is None]
    if unnamed:
        raise file_error(path, f"label {unnamed[0]} has no object name")
