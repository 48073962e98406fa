"""The weights of torchvision backbones: which names torchvision knows, where the ImageNet
weights of one come from (torchvision's ``Weights`` metadata), where they are kept (torch.hub's
cache), downloading them once (unless offline), and checking them against the hash in their name.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import urlparse

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.progress import note, progress_enabled

OFFLINE_VARIABLE = "LAR_OFFLINE"


def check_model_name(model_name: str) -> None:
    """Refuse names torchvision does not know before looking for any weight file."""
    import torchvision

    if model_name not in torchvision.models.list_models(module=torchvision.models):
        raise LarError(
            f"unknown backbone '{model_name}' (hog, pixels, or a torchvision classifier such as "
            "googlenet, resnet50, vgg16)"
        )


def imagenet_weights_url(model_name: str) -> str:
    """Where torchvision downloads the model's default ImageNet weights from."""
    import torchvision

    try:
        default = torchvision.models.get_model_weights(model_name).DEFAULT
    except (ValueError, KeyError, AttributeError):
        raise LarError(f"torchvision has no ImageNet weights for '{model_name}'") from None
    return default.url


def url_file_name(url: str) -> str:
    """The name torch.hub gives a download in its cache: the last part of the URL's path."""
    return os.path.basename(urlparse(url).path)


def offline_by_environment() -> bool:
    """``LAR_OFFLINE=1`` forbids downloads for every run on a machine without a network (or
    where a download must never happen), without adding ``--offline`` to each command."""
    value = os.environ.get(OFFLINE_VARIABLE, "").strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("", "0", "false", "no", "off"):
        return False
    raise LarError(f"{OFFLINE_VARIABLE} must be 1 (no downloads) or 0, got '{value}'")


def find_weights(model_name: str, weights: str | None, offline: bool = False, quiet: bool = False) -> Path | None:
    """The weight file to load: ``--weights PATH``, else torchvision's file in torch.hub's cache,
    downloaded there first if missing (as torchvision does) unless ``offline`` or LAR_OFFLINE.

    Returns None for ``random``. Offline, a missing file is an error that says where to put it:
    a silent random model would corrupt results.
    """
    if weights == "random":
        return None
    if weights:
        path = Path(weights)
        if not path.is_file():
            raise file_error(path, "weight file not found")
        return path
    import torch

    url = imagenet_weights_url(model_name)
    path = Path(torch.hub.get_dir()) / "checkpoints" / url_file_name(url)
    if path.is_file():
        return path
    if offline or offline_by_environment():
        raise LarError(
            f"no ImageNet weights for '{model_name}' offline: put {path.name} in {path.parent}/ "
            f"(TORCH_HOME moves that folder) or pass --weights PATH; --weights random gives "
            f"untrained features. Without --offline / {OFFLINE_VARIABLE}=1 lar downloads it."
        )
    download_weights(url, path, quiet)
    return path


def download_weights(url: str, path: Path, quiet: bool = False) -> None:
    """Download ``url`` to ``path`` with torch.hub's own function: a ``.partial`` file next to
    ``path``, renamed only once complete and matching the hash prefix in its name (the check
    ``load_state_dict_from_url(check_hash=True)`` makes), removed on any failure."""
    import torch

    prefix = torchvision_hash_prefix(path.name)
    note(f"downloading {url} to {path}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.hub.download_url_to_file(url, str(path), hash_prefix=prefix, progress=progress_enabled(quiet))
    except RuntimeError:  # torch.hub's only one: "invalid hash value"
        raise LarError(
            f"{url}: the downloaded file's sha256 does not start with {prefix}, the hash in its "
            f"name (corrupt download?); nothing was saved in {path.parent}/"
        ) from None
    except OSError as exc:  # URLError and HTTPError included: no network, 404, full disk
        reason = getattr(exc, "reason", exc)
        raise LarError(
            f"cannot download {url} ({reason}): put {path.name} in {path.parent}/ or pass --weights PATH"
        ) from None


def torchvision_hash_prefix(file_name: str) -> str | None:
    """torchvision names files ``<model>-<first 8+ hex of sha256>.pth``; None for other names."""
    stem = Path(file_name).stem.rsplit("-", 1)
    if len(stem) == 2 and len(stem[1]) >= 8 and all(c in "0123456789abcdef" for c in stem[1]):
        return stem[1]
    return None


def check_torchvision_hash(path: Path, sha256: str) -> None:
    """A file with torchvision's name must start with the hash it names: catch truncated copies."""
    prefix = torchvision_hash_prefix(path.name)
    if prefix is not None and not sha256.startswith(prefix):
        raise file_error(path, f"sha256 {sha256[:8]}... does not match its name (corrupt copy?)")
