"""SUN360-style panoramas -> a view-grid file (``lar prepare sun360``; see docs/sun360.md).

The pipeline: scan the category folders below ``PANO_ROOT`` (or read a manifest), keep the
chosen categories, split them (seeded, stratified), then for every panorama decode + project +
(weight-free) features in worker processes while the main process runs the CNN on batches.
Every finished panorama is saved at once as a small part file in ``OUT.h5.parts/`` (temp
name, then rename), so a job killed at any moment loses at most the panoramas in flight;
rerunning the same command skips finished parts and finally assembles them, in manifest order,
into ``OUT.h5`` (again temp name, then rename).
Shards (``--shard K/N``) run the same pipeline on every N-th manifest row; :func:`merge_shards`
interleaves them back into the file a single run would have written.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import json
import os
import shutil
import time
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import h5py
import numpy as np

from lar_cli.data.features import FeatureExtractor, build_extractor
from lar_cli.data.projection import project_views, sun360_grid
from lar_cli.data.viewgrid import (
    SPLITS,
    GridSpec,
    ViewGrid,
    ViewGridMeta,
    create_viewgrid,
    open_viewgrid,
)
from lar_cli.errors import LarError, file_error
from lar_cli.env import block_motions
from lar_cli.processes import worker_pool
from lar_cli.progress import progress
from lar_cli.provenance import atomic_path, provenance, sha256_file, write_json_atomic

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MANIFEST_FIELDS = ("path", "category", "split", "sha256")
ASPECT_TOLERANCE = 0.01  # width / height may be 2 +- 1 %: resized SUN360 files are exactly 2:1


@dataclass(frozen=True)
class Sun360Config:
    """Every option of ``lar prepare sun360``; the defaults are the paper's setting."""

    grid: tuple[int, int] = (12, 12)
    fov_deg: float = 45.0
    view_size: int = 224
    backbone: str = "googlenet"
    weights: str | None = None
    offline: bool = False  # never download missing ImageNet weights (LAR_OFFLINE=1 too)
    precision: str = "auto"
    thumbnails: int = 0
    train_fraction: float = 0.8
    val_fraction: float = 0.1  # of the training part
    seed: int = 0
    batch_size: int = 48
    workers: int | None = None  # None: as many as make sense for the backbone
    device: str = "cpu"
    shard: tuple[int, int] | None = None  # (K, N), K counted from 1
    manifest: str | None = None
    dataset: str = "sun360"
    categories: tuple[str, ...] | None = None  # folder names to keep; None: every category
    min_per_category: int = 0  # leave out categories with fewer usable panoramas

    def __post_init__(self) -> None:
        """Refuse impossible settings here, so library callers get the CLI's messages."""
        checks = [
            (0 < self.fov_deg < 180, f"--fov must be between 0 and 180 deg, got {self.fov_deg}"),
            (self.view_size >= 8, f"--view-size must be at least 8 pixels, got {self.view_size}"),
            (self.thumbnails >= 0, f"--thumbnails must be 0 or a size, got {self.thumbnails}"),
            (self.batch_size >= 1, f"--batch-size must be at least 1, got {self.batch_size}"),
            (self.workers is None or self.workers >= 0, f"--workers must be >= 0: {self.workers}"),
            (min(self.grid) >= 1, f"--grid sizes must be positive, got {self.grid}"),
            (self.min_per_category >= 0,
             f"--min-per-category must be 0 or more, got {self.min_per_category}"),
            (not (self.manifest and (self.categories is not None or self.min_per_category)),
             "--categories and --min-per-category choose panoramas while scanning; a --manifest "
             "has already chosen them (its rows are the selection)"),
        ]
        for ok, message in checks:
            if not ok:
                raise LarError(message)
        if self.categories is not None:
            self._check_categories()

    def _check_categories(self) -> None:
        """Names are folder names, stored sorted and once each: the same selection written in
        another order is the same job (``job_key``), so a resume is not refused for it."""
        if isinstance(self.categories, str):
            raise LarError("categories must be a sequence of names (see parse_categories)")
        names = tuple(sorted(set(self.categories)))
        if not names or "" in names:
            raise LarError("--categories names no category (or an empty one)")
        for name in names:
            if "/" in name:
                raise LarError(f"--categories: '{name}' is neither a file nor a category (folder) name")
        object.__setattr__(self, "categories", names)  # frozen: normalised once, here

    def job_key(self) -> dict[str, Any]:
        """The options that change the output (not how many workers compute it, nor whether
        the weights could be downloaded: their sha256 is part of the job anyway)."""
        key = asdict(self)
        key.pop("workers")
        key.pop("offline")
        return key


# ------------------------------------------------------------------------------- the inputs


@dataclass(frozen=True)
class Entry:
    """One manifest row: a panorama, its category, its split and its content hash."""

    path: str  # relative to PANO_ROOT, with forward slashes
    category: str
    split: str
    sha256: str


@dataclass
class Inventory:
    """The manifest rows plus everything that was left out while scanning, with reasons."""

    entries: list[Entry]
    skipped: dict[str, str] = field(default_factory=dict)  # relative path -> reason


@dataclass(frozen=True)
class CategoryFolder:
    """A folder below PANO_ROOT that holds panoramas directly: one category."""

    rel: str  # its path below PANO_ROOT, with forward slashes (``indoor/bedroom``)
    files: tuple[Path, ...]  # its image files, sorted by name

    @property
    def name(self) -> str:
        """The class name: the folder's own name, wherever it sits."""
        return self.rel.rsplit("/", 1)[-1]


def find_category_folders(root: Path) -> tuple[list[CategoryFolder], list[str]]:
    """Every folder below ``root`` that holds images, at any depth, in sorted path order (a
    folder's own images before its subfolders'), and the folders that hold nothing at all.

    SUN360 is distributed nested (``pano1024x512/indoor/bedroom/*.jpg``), so the category is
    whichever folder holds the images; images directly in ``root`` belong to no category.
    Symbolic links are followed (a hand-made subset is often a folder of links), each real
    folder once, so a link loop cannot recurse forever.
    """
    folders: list[CategoryFolder] = []
    empty: list[str] = []
    visited: set[Path] = set()

    def visit(folder: Path, rel: str) -> None:
        real = folder.resolve()
        if real in visited:
            return
        visited.add(real)
        try:
            children = sorted(folder.iterdir())
        except OSError as exc:
            raise file_error(folder, f"cannot be read ({exc.strerror})") from None
        images = tuple(p for p in children if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        subfolders = [p for p in children if p.is_dir()]
        if rel and images:
            folders.append(CategoryFolder(rel, images))
        elif rel and not subfolders:
            empty.append(rel)
        for sub in subfolders:
            visit(sub, f"{rel}/{sub.name}" if rel else sub.name)

    visit(root, "")
    return folders, empty


def select_categories(
    root: Path, folders: list[CategoryFolder], requested: tuple[str, ...] | None
) -> tuple[list[CategoryFolder], dict[str, str]]:
    """The folders named by ``--categories`` (all when None), and the others with a reason.

    A class is a folder name, so two chosen folders of one name (``indoor/x``, ``outdoor/x``)
    would silently merge two scene types; that is refused, naming both. A name that is not
    chosen cannot clash.
    """
    found = sorted({f.name for f in folders})
    missing = [name for name in requested or () if name not in found]
    if missing:
        raise file_error(root, f"--categories: no folder named {', '.join(missing)} holds panoramas; "
                               f"found: {', '.join(found)}")
    keep = set(found if requested is None else requested)
    chosen = [f for f in folders if f.name in keep]
    left_out = {f"{f.rel}/": "category not selected (--categories)" for f in folders if f.name not in keep}
    where: dict[str, str] = {}
    for f in chosen:
        if f.name in where:
            raise file_error(root, f"category '{f.name}' is both {where[f.name]}/ and {f.rel}/ "
                                   "(a class is a folder name: rename one, or leave it out with --categories)")
        where[f.name] = f.rel
    return chosen, left_out


def _distinct_entries(
    root: Path, folders: list[CategoryFolder], digests: dict[Path, str | None]
) -> tuple[list[Entry], dict[str, str]]:
    """Manifest rows of ``folders``' files, leaving out empty files (digest None) and
    duplicates (same sha256; the first file in order is kept)."""
    entries: list[Entry] = []
    skipped: dict[str, str] = {}
    first_of: dict[str, str] = {}
    for path in (p for f in folders for p in f.files):
        rel = path.relative_to(root).as_posix()
        digest = digests[path]
        if digest is None:
            skipped[rel] = "empty file"
        elif digest in first_of:
            skipped[rel] = f"duplicate of {first_of[digest]}"
        else:
            first_of[digest] = rel
            entries.append(Entry(rel, path.parent.name, "", digest))
    return entries, skipped


def scan_panoramas(
    root: Path,
    quiet: bool = False,
    *,
    categories: tuple[str, ...] | None = None,
    min_per_category: int = 0,
) -> Inventory:
    """Find the panoramas of every category folder below ``root`` (or of ``categories``),
    hash each file, drop empty files and duplicates, then categories with fewer than
    ``min_per_category`` panoramas left.

    Duplicates (same sha256) keep the first file in sorted order; empty category folders and
    left-out categories are reported (``"<folder>/"`` -> reason), because a category silently
    missing would change the class list. When small categories go, the duplicate check runs
    again over what is left, so no kept file is dropped as a copy of a file that is not kept.
    """
    if not root.is_dir():
        raise file_error(root, "no such folder")
    folders, empty = find_category_folders(root)
    chosen, skipped = select_categories(root, folders, categories)
    skipped.update({f"{rel}/": "empty category folder (no .jpg/.png files)" for rel in empty})
    files = [p for f in chosen for p in f.files]
    digests = {path: sha256_file(path) if path.stat().st_size else None
               for path in progress(files, total=len(files), desc="hashing", quiet=quiet)}
    entries, dropped = _distinct_entries(root, chosen, digests)
    counts = collections.Counter(e.category for e in entries)
    small = [f for f in chosen if counts[f.name] < min_per_category]
    if small:
        skipped.update({f"{f.rel}/": f"fewer than {min_per_category} panoramas (has {counts[f.name]}; "
                                     "--min-per-category)" for f in small})
        chosen = [f for f in chosen if counts[f.name] >= min_per_category]
        entries, dropped = _distinct_entries(root, chosen, digests)
    if not entries:
        if small:
            raise file_error(root, f"no category has {min_per_category} or more panoramas "
                                   f"(the most is {max(counts.values(), default=0)}; see --min-per-category)")
        raise file_error(root, "no panoramas found (expected <category>/*.jpg or *.png, at any depth)")
    return Inventory(entries, {**skipped, **dropped})


def assign_splits(entries: list[Entry], train: float, val: float, seed: int) -> list[Entry]:
    """Seeded split, stratified by category: ``1 - train`` of each category is test, ``val`` of
    the rest is validation. Rows keep their order; only their ``split`` is filled in."""
    if not (0 < train <= 1 and 0 <= val < 1):
        raise LarError(f"--split must be in (0, 1] and --val in [0, 1), got {train} and {val}")
    rng = np.random.default_rng(seed)
    split_of: dict[int, str] = {}
    by_category: dict[str, list[int]] = collections.defaultdict(list)
    for i, entry in enumerate(entries):
        by_category[entry.category].append(i)
    for category in sorted(by_category):
        rows = rng.permutation(by_category[category])
        n_test = int(round(len(rows) * (1 - train)))
        n_val = int(round((len(rows) - n_test) * val))
        for k, row in enumerate(rows):
            split_of[int(row)] = "test" if k < n_test else "val" if k < n_test + n_val else "train"
    return [replace(e, split=split_of[i]) for i, e in enumerate(entries)]


def write_manifest(path: Path, entries: list[Entry]) -> None:
    """The manifest CSV (format: data_manifests/README.md), written atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(MANIFEST_FIELDS)
            for e in entries:
                writer.writerow([e.path, e.category, e.split, e.sha256])


def read_manifest(path: Path, root: Path, quiet: bool = False) -> Inventory:
    """Rows of a manifest, each checked against ``root``: a manifest promises an exact split,
    so a missing or changed file is an error rather than a silently different dataset."""
    if not path.is_file():
        raise file_error(path, "no such manifest")
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        if tuple(reader.fieldnames or ()) != MANIFEST_FIELDS:
            raise file_error(path, f"header must be {','.join(MANIFEST_FIELDS)}")
        rows = list(reader)
    entries = []
    seen: set[str] = set()
    for line, row in progress(enumerate(rows, start=2), len(rows), "checking", quiet):
        if row["split"] not in SPLITS:
            raise file_error(path, f"line {line}: split '{row['split']}' is not one of {SPLITS}")
        if row["path"] in seen:
            raise file_error(path, f"line {line}: {row['path']} is listed twice")
        seen.add(row["path"])
        image = root / row["path"]
        if not image.is_file():
            raise file_error(image, f"listed in {path} (line {line}) but missing")
        if sha256_file(image) != row["sha256"]:
            raise file_error(image, f"changed since {path} was written (sha256 differs)")
        entries.append(Entry(row["path"], row["category"], row["split"], row["sha256"]))
    if not entries:
        raise file_error(path, "manifest lists no panoramas")
    return Inventory(entries)


# ----------------------------------------------------------------------- one panorama (worker)


class PanoramaError(Exception):
    """A panorama that cannot be used; the message is the reason listed in the output."""


def load_panorama(path: Path) -> np.ndarray:
    """Decode to RGB uint8 (H, W, 3): grey becomes three channels, 16-bit is scaled to 8-bit,
    alpha is dropped; anything not 2:1 is refused (it does not cover the sphere)."""
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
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
    if abs(w / h - 2) > 2 * ASPECT_TOLERANCE:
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


def rendered_stream(
    spec: RenderSpec, tasks: list[tuple[int, Path]], workers: int
) -> Iterator[Rendered]:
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
            "a worker process died (out of memory?); finished panoramas are kept, "
            "rerun the same command to resume"
        ) from None


def extract(extractor: FeatureExtractor, views: np.ndarray, batch_size: int) -> np.ndarray:
    """Features of one panorama's views in fixed batches (so results never depend on which
    other panoramas were in flight: a resumed or sharded run gives identical numbers)."""
    return np.concatenate(
        [extractor(views[i : i + batch_size]) for i in range(0, len(views), batch_size)]
    )


# ------------------------------------------------------------------------ resumable storage


class PartStore:
    """Finished panoramas of one job, one small file each, in ``OUT.h5.parts/``.

    ``job.json`` pins the options; a rerun with other options refuses to mix results.
    """

    def __init__(self, out_path: Path, job: dict[str, Any]):
        self.dir = out_path.with_name(out_path.name + ".parts")
        self.dir.mkdir(parents=True, exist_ok=True)
        # A job killed while writing the final file leaves its temporary sibling behind
        # (atomic_path cannot clean up after SIGKILL); one job per output, so it is stale.
        for stale in out_path.parent.glob(f".{out_path.name}.tmp-*"):
            stale.unlink()
        job_file = self.dir / "job.json"
        if job_file.is_file():
            previous = json.loads(job_file.read_text(encoding="utf-8"))
            if previous != json.loads(json.dumps(job, default=str)):
                raise file_error(
                    self.dir,
                    "holds an unfinished job with other options or inputs; rerun it with the "
                    "same options, or delete the folder to start over",
                )
        else:
            write_json_atomic(job_file, job)

    def _part(self, row: int) -> Path:
        return self.dir / f"{row:07d}.npz"

    def _skip(self, row: int) -> Path:
        return self.dir / f"{row:07d}.skip.json"

    def done(self, row: int) -> bool:
        return self._part(row).is_file() or self._skip(row).is_file()

    def save(self, row: int, feats: np.ndarray, thumbs: np.ndarray | None) -> None:
        arrays = {"feats": feats} if thumbs is None else {"feats": feats, "thumbs": thumbs}
        tmp = self.dir / f"{row:07d}.tmp.npz"
        np.savez(tmp, **arrays)
        os.replace(tmp, self._part(row))

    def save_skip(self, row: int, reason: str) -> None:
        write_json_atomic(self._skip(row), {"reason": reason})

    def load(self, row: int) -> dict[str, np.ndarray] | None:
        """The arrays of a finished row, or None when the panorama was skipped."""
        if not self._part(row).is_file():
            return None
        with np.load(self._part(row)) as data:
            return {k: data[k] for k in data.files}

    def skip_reason(self, row: int) -> str | None:
        path = self._skip(row)
        return json.loads(path.read_text(encoding="utf-8"))["reason"] if path.is_file() else None

    def remove(self) -> None:
        shutil.rmtree(self.dir)


# ------------------------------------------------------------------------------- the job


@dataclass
class PrepareSummary:
    """What a run did, for the CLI's report and for callers such as ``lar reproduce``."""

    out_path: Path
    manifest_path: Path
    sizes: dict[str, int]
    skipped: dict[str, str]
    resumed: int  # panoramas found finished from an earlier, interrupted run
    seconds: float


def parse_categories(text: str) -> tuple[str, ...]:
    """``--categories``: the lines of a file when ``text`` names one (blank lines and ``#``
    comments ignored), otherwise comma-separated names (``bedroom,beach``)."""
    path = Path(text)
    if not path.is_file():
        return tuple(name.strip() for name in text.split(",") if name.strip())
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise file_error(path, "is not a UTF-8 text file of category names") from None
    names = tuple(name for name in (line.split("#", 1)[0].strip() for line in lines) if name)
    if not names:
        raise file_error(path, "lists no category names (one a line, # starts a comment)")
    return names


def parse_shard(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N) with 1 <= K <= N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise LarError(f"--shard must look like K/N (e.g. 2/8), got '{text}'") from None
    if not 1 <= k <= n:
        raise LarError(f"--shard {text}: K must be between 1 and N")
    return k, n


def manifest_path_for(out_path: Path) -> Path:
    """The manifest written next to an output: ``OUT.manifest.csv``."""
    return out_path.with_name(out_path.stem + ".manifest.csv")


def default_workers(extractor: FeatureExtractor, device: str) -> int:
    """Weight-free backbones, or a CNN on a GPU: every core renders. A CNN on the CPU needs
    the cores itself, and one or two workers keep it fed (rendering is a few % of its time)."""
    cores = os.cpu_count() or 1
    if extractor.in_worker or device.startswith("cuda"):
        return max(1, cores - (0 if extractor.in_worker else 1))
    return max(1, min(2, cores // 4))


def _inventory(pano_root: Path, config: Sun360Config, quiet: bool) -> Inventory:
    if config.manifest:
        return read_manifest(Path(config.manifest), pano_root, quiet)
    inventory = scan_panoramas(pano_root, quiet, categories=config.categories,
                               min_per_category=config.min_per_category)
    inventory.entries = assign_splits(
        inventory.entries, config.train_fraction, config.val_fraction, config.seed
    )
    return inventory


def _my_rows(entries: list[Entry], shard: tuple[int, int] | None) -> list[int]:
    """Manifest rows this job renders: all of them, or every N-th one for shard K/N."""
    if shard is None:
        return list(range(len(entries)))
    k, n = shard
    return [i for i in range(len(entries)) if i % n == k - 1]


def prepare_sun360(
    pano_root: str | Path, out_path: str | Path, config: Sun360Config, quiet: bool = False
) -> PrepareSummary:
    """Build (or resume building) the view-grid file ``out_path`` from a panorama folder."""
    start = time.monotonic()
    pano_root, out_path = Path(pano_root), Path(out_path)
    inventory = _inventory(pano_root, config, quiet)
    entries = inventory.entries
    extractor = build_extractor(
        config.backbone, config.weights, config.device, config.precision, config.seed,
        offline=config.offline, quiet=quiet,
    )
    manifest_path = manifest_path_for(out_path)
    write_manifest(manifest_path, entries)
    manifest_sha = sha256_file(manifest_path)
    grid = sun360_grid(*config.grid)
    rows = _my_rows(entries, config.shard)
    job = {"config": config.job_key(), "manifest_sha256": manifest_sha,
           "weights_sha256": extractor.weights_sha256}
    store = PartStore(out_path, job)
    todo = [r for r in rows if not store.done(r)]
    tasks = [(r, pano_root / entries[r].path) for r in todo]
    _render_parts(store, tasks, grid, extractor, config, quiet)

    skipped = dict(inventory.skipped)
    for r in rows:
        reason = store.skip_reason(r)
        if reason is not None:
            skipped[entries[r].path] = reason
    kept = {s: [r for r in rows if entries[r].split == s and entries[r].path not in skipped]
            for s in SPLITS}
    classes = sorted({e.category for e in entries})
    meta = _meta(config, grid, classes, extractor, manifest_sha, skipped)
    if config.shard is not None:
        meta.extra["shard"] = {"index": config.shard[0], "count": config.shard[1], "rows": kept}
    labels = {s: [classes.index(entries[r].category) for r in kept[s]] for s in SPLITS}
    ids = {s: [entries[r].path for r in kept[s]] for s in SPLITS}
    thumb = (config.thumbnails, config.thumbnails) if config.thumbnails else None
    write_instances(out_path, meta, thumb, labels, ids,
                    lambda s, i: store.load(kept[s][i]), quiet)
    store.remove()
    sizes = {s: len(kept[s]) for s in SPLITS}
    return PrepareSummary(out_path, manifest_path, sizes, skipped, len(rows) - len(todo),
                          time.monotonic() - start)


def _render_parts(store: PartStore, tasks: list[tuple[int, Path]], grid: GridSpec,
                  extractor: FeatureExtractor, config: Sun360Config, quiet: bool) -> None:
    """Render, featurise and save every task; CNN inference here overlaps the workers."""
    spec = RenderSpec(grid, config.fov_deg, config.view_size, config.thumbnails,
                      extractor if extractor.in_worker else None)
    workers = config.workers
    if workers is None:
        workers = default_workers(extractor, config.device)
    # closing: an interruption here (Ctrl-C during the CNN) stops the workers now, not at exit
    with contextlib.closing(rendered_stream(spec, tasks, workers)) as stream:
        for result in progress(stream, total=len(tasks), desc="panoramas", quiet=quiet):
            if result.error:
                store.save_skip(result.row, result.error)
                continue
            feats = result.feats
            if feats is None:
                feats = extract(extractor, result.views, config.batch_size)
            store.save(result.row, feats.reshape(*grid.shape, -1).astype(np.float16), result.thumbs)


def _meta(config: Sun360Config, grid: GridSpec, classes: list[str],
          extractor: FeatureExtractor, manifest_sha: str, skipped: dict[str, str]) -> ViewGridMeta:
    """The file's metadata: the paper's episode setting plus how the features were made."""
    return ViewGridMeta(
        dataset=config.dataset,
        grid=grid,
        classes=classes,
        feature_dim=extractor.dim,
        motions=block_motions(2, 3),  # the paper's 5 x 7 block of moves
        default_T=5,
        proprio_axis="elevation",
        backbone=extractor.name,
        weights_sha256=extractor.weights_sha256,
        fov_deg=config.fov_deg,
        view_size=(config.view_size, config.view_size),
        provenance=provenance(
            asdict(config), {"manifest": manifest_sha, "weights": extractor.weights_sha256}
        ),
        extra={"weights": extractor.weights_label, "manifest_sha256": manifest_sha,
               "skipped": dict(sorted(skipped.items()))},
    )


def write_instances(
    out_path: Path,
    meta: ViewGridMeta,
    thumb: tuple[int, int] | None,
    labels: dict[str, list[int]],
    ids: dict[str, list[str]],
    arrays: Callable[[str, int], dict[str, np.ndarray]],
    quiet: bool = False,
) -> None:
    """Write a view-grid file one instance at a time (memory stays flat), atomically.

    ``arrays(split, i)`` gives instance i's ``feats`` (and ``thumbs``): parts of a job, or
    instances of shard files being merged.
    """
    sizes = {s: len(labels[s]) for s in SPLITS}
    with atomic_path(out_path) as tmp:
        with create_viewgrid(tmp, meta, sizes, thumb) as handle:
            for split in SPLITS:
                if not sizes[split]:
                    continue
                group = handle[split]
                for i in progress(range(sizes[split]), sizes[split], f"writing {split}", quiet):
                    item = arrays(split, i)
                    group["feats"][i] = item["feats"]
                    if thumb:
                        group["views"][i] = item["thumbs"]
                group["labs"][...] = np.asarray(labels[split], dtype=np.int64)
                group["ids"][...] = np.asarray(ids[split], dtype=object)


# ------------------------------------------------------------------------------ merging


def merge_shards(shard_paths: list[Path], out_path: Path, quiet: bool = False) -> dict[str, int]:
    """Join the files of ``--shard 1/N`` .. ``N/N`` into the file one run would have written."""
    grids = [open_viewgrid(p) for p in shard_paths]
    infos = []
    for grid in grids:
        info = grid.meta.extra.get("shard")
        if not info:
            raise file_error(grid.path, "not a shard (it was prepared without --shard K/N)")
        infos.append(info)
    count = infos[0]["count"]
    indices = sorted(info["index"] for info in infos)
    if indices != list(range(1, count + 1)):
        missing = sorted(set(range(1, count + 1)) - set(indices))
        raise LarError(
            f"merge needs each of shards 1..{count} exactly once; got {indices}"
            + (f" (missing {', '.join(map(str, missing))})" if missing else "")
        )
    first = grids[0].meta
    for grid in grids[1:]:
        _check_same_job(first, grids[0].has_views, grid)
    skipped: dict[str, str] = {}
    for grid in grids:
        skipped.update(grid.meta.extra["skipped"])
    extra = {k: v for k, v in first.extra.items() if k != "shard"}
    extra["skipped"] = dict(sorted(skipped.items()))
    config = json.loads(first.provenance.get("config", "{}"))
    config["shard"] = None
    inputs = {g.path.name: sha256_file(g.path) for g in grids}
    meta = replace(first, extra=extra, provenance=provenance(config, inputs))
    # Global manifest row -> (shard, position in that shard), split by split.
    where = {s: sorted((row, k, i) for k, info in enumerate(infos)
                       for i, row in enumerate(info["rows"][s])) for s in SPLITS}
    handles = [h5py.File(g.path, "r") for g in grids]
    try:
        labels = {s: [int(handles[k][s]["labs"][i]) for _, k, i in where[s]] for s in SPLITS}
        ids = {s: [_text(handles[k][s]["ids"][i]) for _, k, i in where[s]] for s in SPLITS}
        thumb = tuple(handles[0]["train"]["views"].shape[3:5]) if grids[0].has_views else None

        def arrays(split: str, i: int) -> dict[str, np.ndarray]:
            _, k, j = where[split][i]
            group = handles[k][split]
            item = {"feats": group["feats"][j]}
            if thumb:
                item["thumbs"] = group["views"][j]
            return item

        write_instances(out_path, meta, thumb, labels, ids, arrays, quiet)
    finally:
        for handle in handles:
            handle.close()
    return {s: len(where[s]) for s in SPLITS}


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _check_same_job(first: ViewGridMeta, first_has_views: bool, grid: ViewGrid) -> None:
    """Shards of one job share the manifest, the grid, the backbone and its weights."""
    meta = grid.meta
    for key in ("classes", "grid", "feature_dim", "backbone", "weights_sha256", "fov_deg",
                "view_size", "dataset"):
        if getattr(meta, key) != getattr(first, key):
            raise file_error(grid.path, f"{key} differs from the first shard's: not the same job")
    if grid.has_views != first_has_views:
        raise file_error(grid.path, "thumbnails differ from the first shard's: not the same job")
    if meta.extra.get("manifest_sha256") != first.extra.get("manifest_sha256"):
        raise file_error(grid.path, "made from another manifest than the first shard's")
