"""Torchvision classifiers as feature extractors, run by torch: the network built with its
weights (see :mod:`~lar_cli.data.features.weights`), cut before its last linear layer, behind
ImageNet normalisation, BatchNorm folded, in the precision the hardware runs fast."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lar_cli.core.errors import LarError, file_error, one_line
from lar_cli.core.provenance import sha256_file
from lar_cli.data.features.base import IMAGENET_MEAN, IMAGENET_STD, PRECISIONS, BatchedExtractor
from lar_cli.data.features.weights import check_model_name, check_torchvision_hash, find_weights

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo's names of bf16 arithmetic units


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags as Linux lists them (none where there is no such file)."""
    try:
        text = Path(cpuinfo).read_text(encoding="ascii", errors="replace")
    except OSError:
        return set()
    line = next((line for line in text.splitlines() if line.startswith(("flags", "Features"))), "")
    return set(line.partition(":")[2].split())


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` means bf16 where the hardware runs it fast: bf16 GPUs, and CPUs with bf16
    arithmetic units (AMX or AVX512-BF16). AVX-512 alone is not enough: oneDNN then emulates
    bf16, which ran GoogLeNet at under half its fp32 speed (benchmarks/precision.py)."""
    import torch

    if precision not in PRECISIONS:
        raise LarError(f"unknown precision '{precision}' (choose from {', '.join(PRECISIONS)})")
    if precision != "auto":
        return precision
    if device.startswith("cuda"):
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_flags() & set(BF16_CPU_FLAGS) else "fp32"


def _replace_classifier(model: Any) -> int:
    """Swap the LAST linear layer for identity; return its input width (the feature size)."""
    import torch

    linears = [(n, m) for n, m in model.named_modules() if isinstance(m, torch.nn.Linear)]
    if not linears:
        raise LarError("this torchvision model has no final linear classifier to remove")
    name, layer = linears[-1]
    parent = model.get_submodule(name.rsplit(".", 1)[0]) if "." in name else model
    setattr(parent, name.rsplit(".", 1)[-1], torch.nn.Identity())
    return int(layer.in_features)


def _random_init(model: Any) -> None:
    """He-normal weights: torchvision's own GoogLeNet init (std 0.01) shrinks activations to
    ~1e-12, which float16 storage turns into zeros; He init keeps them at unit scale."""
    import torch

    for module in model.modules():
        if isinstance(module, (torch.nn.Conv2d, torch.nn.Linear)):
            torch.nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            if module.bias is not None:
                torch.nn.init.zeros_(module.bias)


def _fold_batchnorm(model: Any) -> Any:
    """Fold eval-mode BatchNorm into the preceding convolutions (fewer passes over memory).

    Uses torch.fx; models it cannot trace run unfolded, which gives the same numbers, slower.
    """
    from torch.fx.experimental.optimization import fuse

    try:
        return fuse(model)
    except Exception:  # noqa: BLE001 - fx tracing fails on data-dependent control flow
        return model


def build_torchvision_model(model_name: str, weight_path: Path | None, seed: int) -> Any:
    """An eval-mode torchvision classifier with ImageNet weights (or seeded random ones)."""
    import torch
    import torchvision

    kwargs: dict[str, Any] = {}
    if model_name in ("googlenet", "inception_v3"):
        # The ImageNet files were trained on the original normalisation and hold the auxiliary
        # heads; build the matching network and drop the heads after loading.
        kwargs = {"aux_logits": True, "transform_input": True, "init_weights": False}
    torch.manual_seed(seed)
    model = torchvision.models.get_model(model_name, weights=None, **kwargs)
    if weight_path is None:
        _random_init(model)
    else:
        state = torch.load(weight_path, map_location="cpu", weights_only=True)
        try:
            model.load_state_dict(state)
        except (RuntimeError, TypeError, AttributeError) as exc:
            reason = one_line(exc, first=True, limit=160)
            raise file_error(weight_path, f"does not hold {model_name} weights ({reason})") from None
    if hasattr(model, "aux_logits"):
        model.aux_logits = False
        model.aux1 = model.aux2 = model.AuxLogits = None
    return model.eval()


def imagenet_input(model: Any) -> Any:
    """``model`` behind ImageNet normalisation of RGB uint8 views (B, h, w, 3).

    Part of the network, so both runtimes compute the same function of the same pixels and
    OpenVINO fuses the normalisation into its first convolution. Channels-last for free: the
    (B, 3, h, w) permute of an (B, h, w, 3) array has channels-last strides.
    """
    import torch

    class ImageNetInput(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = model
            self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1) * 255)
            self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1) * 255)

        def forward(self, views: torch.Tensor) -> torch.Tensor:
            return self.net((views.permute(0, 3, 1, 2).float() - self.mean) / self.std)

    return ImageNetInput().eval()


class TorchExtractor(BatchedExtractor):
    """A torchvision classifier cut before its last linear layer, run on batches.

    bf16 autocast with channels-last tensors and BatchNorm folded into the convolutions is
    several times faster than a plain fp32 loop on AMX CPUs and changes features only slightly
    (cosine > 0.99; tests/test_features.py checks it).
    """

    in_worker = False
    runtime = "torch"

    def __init__(
        self,
        name: str,
        weights: str | None = None,
        device: str = "cpu",
        precision: str = "auto",
        seed: int = 0,
        offline: bool = False,
        quiet: bool = False,
    ):
        import torch

        if device.startswith("cuda") and not torch.cuda.is_available():
            raise LarError("--device cuda asked for, but torch sees no CUDA device")
        check_model_name(name)
        path = find_weights(name, weights, offline, quiet)
        self.name = name
        self.weights_sha256 = sha256_file(path) if path else ""
        if path is not None:
            check_torchvision_hash(path, self.weights_sha256)
        self.weights_label = path.name if path else f"random (seed {seed})"
        model = build_torchvision_model(name, path, seed)
        self.dim = _replace_classifier(model)
        self.device = torch.device(device)
        self.precision = resolve_precision(precision, device)
        self.runtime_label = f"torch {torch.__version__} ({self.precision}, {device})"
        folded = _fold_batchnorm(model).to(memory_format=torch.channels_last)
        self.model = imagenet_input(folded).to(self.device)

    def __call__(self, views: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(views)).to(self.device)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
                out = self.model(x)
            return out.float().cpu().numpy()
