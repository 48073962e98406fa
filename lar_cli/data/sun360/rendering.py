"""One panorama turned into views (and, for weight-free backbones, features), in worker processes.

Workers decode and project; the main process runs a CNN on what they hand back, so rendering
overlaps inference. :func:`rendered_stream` keeps a bounded window of panoramas in flight.
"""

from __future__ import annotations

import collections
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lar_cli.core.errors import LarError
from lar_cli.core.processes import worker_pool
from lar_cli.data.features import FeatureExtractor
from lar_cli.data.projection import project_views
from lar_cli.data.viewgrid import GridSpec

ASPECT_TOLERANCE = 0.01  # width / height may be 2 +- 1 %: resized SUN360 files are exactly 2:1


def is_two_to_one(height: int, width: int) -> bool:
    """Whether an image of ``height`` x ``width`` is 2:1 (equirectangular) within the tolerance."""
    return height > 0 and abs(width / height - 2) <= 2 * ASPECT_TOLERANCE


class PanoramaError(Exception):
    """A panorama that cannot be used; the message is the reason listed in the output."""


# What libjpeg says on stderr, and nowhere else, when it decodes a file whose image data is
# damaged: OpenCV then returns an image with garbage or grey blocks, as if nothing happened.
DAMAGED_JPEG = ("Corrupt JPEG data", "Premature end of JPEG file")


def _decode(data: np.ndarray) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` of ``data`` and what the image libraries printed on stderr meanwhile.

    OpenCV has no API for libjpeg's warnings, which go to file descriptor 2 from C; so fd 2 is
    pointed at a temporary file for the call (a file, not a pipe: it cannot fill up and block).
    Whatever another thread writes there meanwhile comes back with the decoder's messages, and
    is passed on, not lost.
    """
    with tempfile.TemporaryFile() as sink:
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        sink.seek(0)
        return img, sink.read().decode("utf-8", "replace").strip()


def load_panorama(path: Path) -> np.ndarray:
    """Decode to RGB uint8 (H, W, 3): grey becomes three channels, 16-bit is scaled to 8-bit,
    alpha is dropped; anything not 2:1 is refused (it does not cover the sphere), and so is a
    JPEG whose data libjpeg finds damaged. Other messages of the decoder are passed on to
    stderr with the file's name, which the library alone does not give."""
    data = np.fromfile(path, dtype=np.uint8)
    img, messages = _decode(data) if data.size else (None, "")
    damaged = [line for line in messages.splitlines() if line.startswith(DAMAGED_JPEG)]
    if damaged:
        raise PanoramaError(f"corrupt JPEG data (libjpeg: {damaged[0]})")
    for line in messages.splitlines():
        print(f"{path}: {line}", file=sys.stderr)
    if img is None:
        raise PanoramaError("cannot be decoded (corrupt or not an image)")
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise PanoramaError(f"unsupported pixel type {img.dtype}")
    if img.ndim == 2 or img.shape[2] == 1:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    if not is_two_to_one(h, w):
        raise PanoramaError(f"{w}x{h} is not a 2:1 equirectangular panorama")
    return img


@dataclass(frozen=True)
class RenderSpec:
    """What a worker needs to turn a panorama file into views (and weight-free features)."""

    grid: GridSpec
    fov_deg: float
    view_size: int
    thumbnails: int
    extractor: FeatureExtractor | None  # set when it runs in the workers


@dataclass
class Rendered:
    """A worker's answer for one manifest row."""

    row: int
    error: str = ""
    views: np.ndarray | None = None  # (n_views, h, w, 3) when the main process extracts
    feats: np.ndarray | None = None  # (n_views, F) when the worker did
    thumbs: np.ndarray | None = None  # (n_elev, n_azim, s, s, 3)


def render(spec: RenderSpec, row: int, path: Path) -> Rendered:
    """Decode, project and (for weight-free backbones) featurise one panorama."""
    try:
        pano = load_panorama(path)
    except PanoramaError as exc:
        return Rendered(row, error=str(exc))
    views = project_views(pano, spec.grid, spec.fov_deg, (spec.view_size, spec.view_size))
    flat = views.reshape(-1, *views.shape[2:])
    thumbs = None
    if spec.thumbnails:
        size = (spec.thumbnails, spec.thumbnails)
        small = [cv2.resize(v, size, interpolation=cv2.INTER_AREA) for v in flat]
        thumbs = np.stack(small).reshape(*views.shape[:2], *size, 3)
    if spec.extractor is not None:
        return Rendered(row, feats=spec.extractor(flat), thumbs=thumbs)
    return Rendered(row, views=flat, thumbs=thumbs)


_WORKER_SPEC: RenderSpec | None = None


def _init_worker(spec: RenderSpec) -> None:
    global _WORKER_SPEC
    _WORKER_SPEC = spec
    cv2.setNumThreads(1)  # parallelism comes from the processes


def _render_in_worker(row: int, path: str) -> Rendered:
    assert _WORKER_SPEC is not None
    return render(_WORKER_SPEC, row, Path(path))


def rendered_stream(spec: RenderSpec, tasks: list[tuple[int, Path]], workers: int) -> Iterator[Rendered]:
    """Render ``tasks`` in order, with at most ``2 * workers`` panoramas in flight.

    The bounded window keeps memory flat however many panoramas there are, and lets the
    workers render ahead while the caller runs the CNN on the previous results.
    """
    if workers == 0:
        for row, path in tasks:
            yield render(spec, row, path)
        return
    try:
        with worker_pool(workers, _init_worker, (spec,)) as pool:
            pending: collections.deque[Future] = collections.deque()
            for row, path in tasks:
                pending.append(pool.submit(_render_in_worker, row, str(path)))
                if len(pending) >= 2 * workers:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
    except BrokenProcessPool:
        raise LarError(
            "a worker process died (out of memory?); finished panoramas are kept, rerun the same command to resume"
        ) from None


def featurised(
    stream: Iterator[Rendered], extractor: FeatureExtractor, batch_size: int
) -> Iterator[tuple[Rendered, np.ndarray | None]]:
    """Each rendered panorama with its features (None when it could not be used), in order.

    The CNN's batches of one panorama are submitted before the previous panorama's features
    are collected, so an asynchronous runtime (OpenVINO) has requests in flight between
    panoramas too. Each panorama's views are cut into the same fixed batches whatever else is
    in flight, so a resumed or sharded run gives identical numbers.
    """
    waiting: tuple[Rendered, Callable[[], np.ndarray | None]] | None = None
    for result in stream:
        if result.views is not None:
            collect = extractor.submit(result.views, batch_size)
        else:
            collect = lambda feats=result.feats: feats  # noqa: E731 - computed in the worker
        if waiting is not None:
            yield waiting[0], waiting[1]()
        waiting = (result, collect)
    if waiting is not None:
        yield waiting[0], waiting[1]()


def default_workers(extractor: FeatureExtractor, device: str) -> int:
    """Weight-free backbones, or a CNN on a GPU: every core renders. A CNN on the CPU needs
    the cores itself, and one or two workers keep it fed (rendering is a few % of its time)."""
    cores = os.cpu_count() or 1
    if extractor.in_worker or device.startswith("cuda"):
        return max(1, cores - (0 if extractor.in_worker else 1))
    return max(1, min(2, cores // 4))
