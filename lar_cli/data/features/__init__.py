"""Feature extractors for rendered views, in a small registry by name.

- ``googlenet`` (the paper's choice) and any other torchvision classification model: the
  output of the layer before the final linear classifier (GoogLeNet: the 1024-d global average
  pool). ImageNet weights are torchvision's: downloaded once into torch.hub's cache (unless
  offline), checked against the hash in their name, then read from there.
- ``hog``: weight-free HOG plus a colour histogram, for benchmarks and tests.
- ``pixels``: the view shrunk to 8 x 8 RGB, for files whose point is the thumbnails.

Every extractor maps a batch of RGB uint8 views (B, h, w, 3) to float32 features (B, dim).
Weight-free extractors are cheap and picklable, so the pipeline runs them inside its worker
processes; CNNs run in the main process on batches, overlapping the workers, with one of two
runtimes: torch (eager, any device) or OpenVINO (CPU only, the same network converted after its
weights are loaded; several times faster there). ``auto`` picks OpenVINO on a CPU when it is
installed.

This module is the registry (:func:`build_extractor`, :func:`resolve_runtime`); the rest lives
apart, each module importing only those above it in this list:

- ``base``: the :class:`FeatureExtractor` protocol, :class:`BatchedExtractor`, shared constants;
- ``weightfree``: ``hog`` and ``pixels``;
- ``weights``: torchvision's names and ImageNet weights: found, downloaded, hash-checked;
- ``torch_cnn``: a torchvision classifier built with its weights and run by torch;
- ``openvino_cnn``: that network converted and run by OpenVINO.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from lar_cli.core.errors import LarError
from lar_cli.core.progress import note
from lar_cli.data.features.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PRECISIONS,
    RUNTIMES,
    BatchedExtractor,
    FeatureExtractor,
)
from lar_cli.data.features.openvino_cnn import (
    OPENVINO_INSTALL,
    ConversionFailed,
    OpenVinoExtractor,
    openvino_module,
)
from lar_cli.data.features.torch_cnn import (
    BF16_CPU_FLAGS,
    TorchExtractor,
    build_torchvision_model,
    cpu_flags,
    resolve_precision,
)
from lar_cli.data.features.weightfree import HogExtractor, PixelExtractor, colour_histograms, hog_features
from lar_cli.data.features.weights import (
    OFFLINE_VARIABLE,
    check_model_name,
    download_weights,
    find_weights,
    imagenet_weights_url,
    offline_by_environment,
)

__all__ = [
    "BF16_CPU_FLAGS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "OFFLINE_VARIABLE",
    "OPENVINO_INSTALL",
    "PRECISIONS",
    "RUNTIMES",
    "WEIGHT_FREE",
    "BatchedExtractor",
    "FeatureExtractor",
    "HogExtractor",
    "OpenVinoExtractor",
    "PixelExtractor",
    "TorchExtractor",
    "build_extractor",
    "build_torchvision_model",
    "check_model_name",
    "colour_histograms",
    "cpu_flags",
    "download_weights",
    "find_weights",
    "hog_features",
    "imagenet_weights_url",
    "offline_by_environment",
    "resolve_precision",
    "resolve_runtime",
]

WEIGHT_FREE: dict[str, Callable[[], FeatureExtractor]] = {
    "hog": HogExtractor,
    "pixels": PixelExtractor,
}


def resolve_runtime(runtime: str, device: str, name: str) -> str:
    """Which runtime runs backbone ``name``: ``auto`` is OpenVINO on a CPU where it is installed
    (several times faster there), torch otherwise and on CUDA; weight-free backbones need none."""
    if runtime not in RUNTIMES:
        raise LarError(f"unknown runtime '{runtime}' (choose from {', '.join(RUNTIMES)})")
    if name in WEIGHT_FREE:
        if runtime != "auto":
            raise LarError(f"backbone '{name}' runs no network; drop --runtime")
        return "numpy"
    on_cuda = device.startswith("cuda")
    if runtime == "openvino":
        if on_cuda:
            raise LarError("--runtime openvino runs on the CPU; use --runtime torch with --device cuda")
        if openvino_module() is None:
            raise LarError(f"--runtime openvino needs the openvino package: {OPENVINO_INSTALL}")
        return "openvino"
    if runtime == "auto" and not on_cuda and openvino_module() is not None:
        return "openvino"
    return "torch"


def build_extractor(
    name: str,
    weights: str | None = None,
    device: str = "cpu",
    precision: str = "auto",
    seed: int = 0,
    offline: bool = False,
    quiet: bool = False,
    runtime: str = "auto",
    cache_dir: Path | None = None,
) -> FeatureExtractor:
    """The extractor called ``name``: a weight-free one, else a torchvision classifier run by
    ``runtime`` (see :func:`resolve_runtime`).

    ``offline`` forbids downloading missing ImageNet weights; ``quiet`` hides the download's
    progress bar (see :func:`find_weights`). ``cache_dir`` keeps OpenVINO's compiled network,
    so a job that resumes does not compile it again.
    """
    chosen = resolve_runtime(runtime, device, name)
    if name in WEIGHT_FREE:
        if weights not in (None, "", "random"):
            raise LarError(f"backbone '{name}' uses no weights; drop --weights")
        return WEIGHT_FREE[name]()
    torch_extractor = TorchExtractor(
        name, weights=weights, device=device, precision=precision, seed=seed, offline=offline, quiet=quiet
    )
    if chosen == "torch":
        return torch_extractor
    try:
        return OpenVinoExtractor(torch_extractor, precision, cache_dir)
    except ConversionFailed as exc:
        if runtime == "openvino":
            raise LarError(f"OpenVINO cannot run backbone '{name}' ({exc}); use --runtime torch") from None
        note(f"warning: OpenVINO cannot run backbone '{name}' ({exc}); running it with torch")
        return torch_extractor
