"""The weight-free extractors: ``hog`` (HOG plus a colour histogram, for benchmarks and tests)
and ``pixels`` (the view shrunk to 8 x 8 RGB, for files whose point is the thumbnails).

Cheap and picklable, so the pipeline runs them inside its worker processes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from lar_cli.data.features.base import BatchedExtractor


def _numpy_label() -> str:
    return f"numpy {np.__version__}"


@dataclass
class HogExtractor(BatchedExtractor):
    """HOG (Dalal & Triggs layout: 16-px cells on the grey view resized to 64 x 64, 9 unsigned
    orientation bins, 2 x 2-cell blocks, L2-Hys; 324-d) plus a joint 4 x 4 x 4 RGB histogram
    (64-d): shape and colour, no weights, any view size.

    Our own vectorised numpy version: OpenCV 5 no longer ships ``cv2.HOGDescriptor`` in its
    main module, and one batched pass is faster than a call per view anyway.
    """

    name: str = "hog"
    dim: int = 324 + 64
    weights_sha256: str = ""
    weights_label: str = "none"
    in_worker: bool = True
    runtime: str = "numpy"
    runtime_label: str = field(default_factory=_numpy_label)

    def __call__(self, views: np.ndarray) -> np.ndarray:
        grey = np.stack([_grey64(v) for v in views])
        out = np.empty((len(views), self.dim), dtype=np.float32)
        out[:, :324] = hog_features(grey)
        out[:, 324:] = colour_histograms(views)
        return out


def _grey64(view: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(view, cv2.COLOR_RGB2GRAY)
    if grey.shape != (64, 64):
        grey = cv2.resize(grey, (64, 64), interpolation=cv2.INTER_AREA)
    return grey


def hog_features(grey: np.ndarray, cell: int = 16, bins: int = 9) -> np.ndarray:
    """HOG of a batch of equal-size grey images (B, H, W) -> (B, blocks * 4 * bins).

    Central-difference gradients, magnitude votes split linearly between the two nearest
    orientation bins, 2 x 2-cell blocks at a one-cell stride, L2-Hys (clip at 0.2).
    """
    img = grey.astype(np.float32)
    n, h, w = img.shape
    gx = np.zeros_like(img)
    gy = np.zeros_like(img)
    np.subtract(img[:, :, 2:], img[:, :, :-2], out=gx[:, :, 1:-1])
    np.subtract(img[:, :-2, :], img[:, 2:, :], out=gy[:, 1:-1, :])
    mag, angle = cv2.cartToPolar(gx.reshape(n * h, w), gy.reshape(n * h, w))  # SIMD, radians
    # Angles in [0, 2 pi) to bin positions shifted one turn up so truncation is floor; a small
    # table then folds opposite directions together (unsigned gradients) and wraps the bins.
    pos = angle * np.float32(bins / np.pi) + np.float32(bins - 0.5)
    whole = pos.astype(np.int32)
    upper = mag * (pos - whole)
    fold = np.arange(3 * bins + 1, dtype=np.int64) % bins
    base = _vote_base(n, h, w, cell, bins)
    size = n * (h // cell) * (w // cell) * bins
    hist = np.bincount((base + fold[whole]).ravel(), weights=(mag - upper).ravel(), minlength=size)
    hist += np.bincount((base + fold[whole + 1]).ravel(), weights=upper.ravel(), minlength=size)
    cy, cx = h // cell, w // cell
    hist = hist.reshape(n, cy, cx, bins)
    blocks = np.concatenate([hist[:, :-1, :-1], hist[:, :-1, 1:], hist[:, 1:, :-1], hist[:, 1:, 1:]], axis=-1).reshape(
        n, (cy - 1) * (cx - 1), 4 * bins
    )
    blocks = np.minimum(blocks / (np.linalg.norm(blocks, axis=-1, keepdims=True) + 1e-6), 0.2)
    blocks = blocks / (np.linalg.norm(blocks, axis=-1, keepdims=True) + 1e-6)
    return blocks.reshape(n, -1).astype(np.float32)


@lru_cache(maxsize=8)
def _vote_base(n: int, h: int, w: int, cell: int, bins: int) -> np.ndarray:
    """Index of bin 0 of each pixel's cell in the flat (image, cell row, cell col, bin) array;
    the same for every batch of one shape, so it is built once."""
    cx = w // cell
    cell_of = (np.arange(h)[:, None] // cell) * cx + np.arange(w)[None, :] // cell
    per_image = (h // cell) * cx
    return ((np.arange(n)[:, None, None] * per_image + cell_of[None]) * bins).reshape(n * h, w)


def colour_histograms(views: np.ndarray, levels: int = 4) -> np.ndarray:
    """Joint RGB histograms (B, levels**3), each summing to 1, in one bincount for the batch.

    ``levels`` must be a power of two.
    """
    bits = levels.bit_length() - 1
    q = views >> (8 - bits)  # quantised levels, still uint8
    code = (q[..., 0].astype(np.int32) << (2 * bits)) | (q[..., 1] << bits) | q[..., 2]
    n_bins = levels**3
    offsets = (np.arange(len(views), dtype=np.int32) * n_bins).reshape(-1, *([1] * (code.ndim - 1)))
    counts = np.bincount((code + offsets).ravel(), minlength=len(views) * n_bins)
    counts = counts.reshape(len(views), n_bins).astype(np.float32)
    return counts / counts.sum(axis=1, keepdims=True)


@dataclass
class PixelExtractor(BatchedExtractor):
    """The view averaged down to 8 x 8 RGB in [0, 1] (192-d): a feature nobody has to trust."""

    name: str = "pixels"
    dim: int = 8 * 8 * 3
    weights_sha256: str = ""
    weights_label: str = "none"
    in_worker: bool = True
    runtime: str = "numpy"
    runtime_label: str = field(default_factory=_numpy_label)

    def __call__(self, views: np.ndarray) -> np.ndarray:
        small = [cv2.resize(v, (8, 8), interpolation=cv2.INTER_AREA) for v in views]
        return np.stack(small).reshape(len(views), -1).astype(np.float32) / 255.0
