"""What every feature extractor is (:class:`FeatureExtractor`), the fixed-batch loop they share
(:class:`BatchedExtractor`) and the names and numbers several of them use."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PRECISIONS = ("auto", "bf16", "fp32")
RUNTIMES = ("auto", "torch", "openvino")


class FeatureExtractor(Protocol):
    """What the preparation pipeline needs from a backbone."""

    name: str
    dim: int
    weights_sha256: str  # "" when no weight file was used
    weights_label: str  # "none", "random (seed N)" or the weight file's name
    in_worker: bool  # cheap and picklable: run it in the worker processes
    runtime: str  # what computes the features: "numpy", "torch" or "openvino"
    runtime_label: str  # the runtime with its version and precision, for provenance

    def __call__(self, views: np.ndarray) -> np.ndarray: ...

    def submit(self, views: np.ndarray, batch_size: int) -> Callable[[], np.ndarray]: ...


class BatchedExtractor:
    """Features of many views in fixed batches: a panorama's views are always cut the same way,
    so its features never depend on what else was in flight (a resumed or sharded run gives
    identical numbers)."""

    def __call__(self, views: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def submit(self, views: np.ndarray, batch_size: int) -> Callable[[], np.ndarray]:
        """Start computing the features of ``views``; the returned function hands them over.

        Synchronous here (computed now); an asynchronous runtime returns while its requests
        run, so the caller can submit the next panorama before collecting this one.
        """
        feats = np.concatenate([self(views[i : i + batch_size]) for i in range(0, len(views), batch_size)])
        return lambda: feats
