"""``prepare_sun360``: the options, then inventory -> render into parts -> one view-grid file."""

from __future__ import annotations

import contextlib
import hashlib
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lar_cli.core.devices import resolve_device
from lar_cli.core.errors import LarError
from lar_cli.core.progress import note, progress
from lar_cli.core.provenance import provenance
from lar_cli.data.features import RUNTIMES, FeatureExtractor, build_extractor
from lar_cli.data.motions import block_motions
from lar_cli.data.outputs import (
    AlreadyDone,
    check_free_space,
    check_split_sizes,
    finished_output,
    preparing,
)
from lar_cli.data.projection import ELEVATION_MODES, sun360_grid
from lar_cli.data.sun360.inventory import (
    Entry,
    Inventory,
    assign_splits,
    manifest_bytes,
    manifest_path_for,
    read_manifest,
    scan_panoramas,
    split_sizes_of,
    write_manifest,
)
from lar_cli.data.sun360.parts import PartStore, parts_dir_for
from lar_cli.data.sun360.rendering import RenderSpec, default_workers, featurised, rendered_stream
from lar_cli.data.sun360.shards import shard_rows
from lar_cli.data.viewgrid import SPLITS, GridSpec, ViewGridMeta, write_instances


@dataclass(frozen=True)
class Sun360Config:
    """Every option of ``lar prepare sun360``; the defaults are the paper's setting."""

    grid: tuple[int, int] = (12, 12)
    elevations: str = "wrap"  # wrap: over the poles (the paper's); clamp: inside +-90 deg, stopping at the edges
    moves: tuple[int, int] = (5, 7)  # the block of moves, d_elev x d_azim sizes (odd: centred on staying)
    steps: int = 5  # the file's default_T: the episode length lar train uses unless told otherwise
    fov_deg: float = 45.0
    view_size: int = 224
    backbone: str = "googlenet"
    weights: str | None = None
    offline: bool = False  # never download missing ImageNet weights (LAR_OFFLINE=1 too)
    precision: str = "auto"
    runtime: str = "auto"  # torch, openvino, or auto: OpenVINO on a CPU where it is installed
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
        """Refuse impossible settings here, so library callers get the CLI's messages (a device
        that is not there among them, before any work)."""
        object.__setattr__(self, "device", resolve_device(self.device))  # frozen: normalised once, here
        checks = [
            (0 < self.fov_deg < 180, f"--fov must be between 0 and 180 deg, got {self.fov_deg}"),
            (self.view_size >= 8, f"--view-size must be at least 8 pixels, got {self.view_size}"),
            (self.thumbnails >= 0, f"--thumbnails must be 0 or a size, got {self.thumbnails}"),
            (self.runtime in RUNTIMES, f"--runtime must be one of {', '.join(RUNTIMES)}, got '{self.runtime}'"),
            (self.batch_size >= 1, f"--batch-size must be at least 1, got {self.batch_size}"),
            (self.workers is None or self.workers >= 0, f"--workers must be >= 0: {self.workers}"),
            (min(self.grid) >= 1, f"--grid sizes must be positive, got {self.grid}"),
            (
                self.elevations in ELEVATION_MODES,
                f"--elevations must be one of {', '.join(ELEVATION_MODES)}, got '{self.elevations}'",
            ),
            (self.steps >= 1, f"--steps must be at least 1, got {self.steps}"),
            (self.min_per_category >= 0, f"--min-per-category must be 0 or more, got {self.min_per_category}"),
            (
                not (self.manifest and (self.categories is not None or self.min_per_category)),
                "--categories and --min-per-category choose panoramas while scanning; a --manifest "
                "has already chosen them (its rows are the selection)",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise LarError(message)
        self._check_moves()
        if self.categories is not None:
            self._check_categories()

    def _check_moves(self) -> None:
        """An odd block (centred on staying put) that the grid can hold: on a clamped axis no
        move longer than from one edge to the other (n - 1 views), on a wrapping one no move
        longer than once round (n views); a longer move would only repeat a shorter one."""
        moves = tuple(int(m) for m in self.moves)
        text = "x".join(map(str, moves))
        if len(moves) != 2 or min(moves) < 1 or not all(m % 2 for m in moves):
            raise LarError(f"--moves sizes must be odd and positive (a block centred on staying put), got {text}")
        grid = self.grid_spec()
        wraps = (grid.wrap_elev, grid.wrap_azim)
        for name, size, n, wrap in zip(("elevation", "azimuth"), moves, grid.shape, wraps):
            longest = n if wrap else n - 1
            if (size - 1) // 2 > longest:
                raise LarError(
                    f"--moves {text} is larger than --grid {self.grid[0]}x{self.grid[1]} allows: on its "
                    f"{'wrapping' if wrap else 'clamped'} {name} axis a move spans at most {longest} views "
                    f"(a block at most {2 * longest + 1} wide)"
                )
        object.__setattr__(self, "moves", moves)  # frozen: normalised once, here

    def grid_spec(self) -> GridSpec:
        """The pose grid the views are rendered on (``--grid`` and ``--elevations``)."""
        return sun360_grid(*self.grid, self.elevations)

    def motions(self) -> np.ndarray:
        """The moves the file declares: the centred ``--moves`` block, stay included."""
        return block_motions((self.moves[0] - 1) // 2, (self.moves[1] - 1) // 2)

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

    def split_advice(self, sizes: dict[str, int]) -> str:
        """Which option to change when the split of ``sizes`` is too small to train on."""
        if self.manifest:
            return f"{self.manifest} records that split: use another manifest, or prepare without --manifest"
        options = [("raise --val", sizes["val"] < 2), ("lower --split", sizes["test"] < 1)]
        advice = ", ".join([name for name, short in options if short] + ["or add panoramas"])
        return f"{advice} (a category gives val and test one each from 3 panoramas on)"

    def recorded(self) -> dict[str, Any]:
        """The options as the file's provenance records them (and the job compares them).

        The options of the look-around setting (``LATER_OPTIONS``) are recorded only when
        they differ from their defaults: a file of the default options records what a file
        made before they existed records, so either is the same job (found done, resumed);
        any other value is recorded, so a resume or rerun with another one is refused."""
        config = asdict(self)
        for name, default in LATER_OPTIONS.items():
            if config[name] == default:
                config.pop(name)
        return config

    def job_key(self) -> dict[str, Any]:
        """The options that change the output (not how many workers compute it, nor whether
        the weights could be downloaded: their sha256 is part of the job anyway; nor the
        runtime asked for: the job pins the one ``auto`` resolved to)."""
        key = self.recorded()
        for name in ("workers", "offline", "runtime"):
            key.pop(name)
        return key


# Options added after files were made with their defaults: recorded only when not at these.
LATER_OPTIONS: dict[str, Any] = {"elevations": "wrap", "moves": (5, 7), "steps": 5}


@dataclass
class PrepareSummary:
    """What a run did, for the CLI's report and for callers such as ``lar reproduce``."""

    out_path: Path
    manifest_path: Path
    sizes: dict[str, int]
    skipped: dict[str, str]
    resumed: int  # panoramas found finished from an earlier, interrupted run
    seconds: float


# Options that change how a file is made, not what it holds: an existing file made with other
# values of these is the same file (its runtime and weights are compared through the job anyway).
NOT_OUTPUT_OPTIONS = ("workers", "offline")


def _inventory(pano_root: Path, config: Sun360Config, quiet: bool) -> Inventory:
    """The rows to render, split, with a split that training and evaluation can use."""
    if config.manifest:
        inventory = read_manifest(Path(config.manifest), pano_root, quiet)
    else:
        inventory = scan_panoramas(
            pano_root, quiet, categories=config.categories, min_per_category=config.min_per_category
        )
        inventory.entries = assign_splits(inventory.entries, config.train_fraction, config.val_fraction, config.seed)
    sizes = split_sizes_of(inventory.entries)
    check_split_sizes(pano_root, sizes, "panoramas", config.split_advice(sizes))
    return inventory


def prepare_sun360(
    pano_root: str | Path,
    out_path: str | Path,
    config: Sun360Config,
    quiet: bool = False,
    scenes: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> PrepareSummary | AlreadyDone:
    """Build (or resume building) the view-grid file ``out_path`` from a panorama folder.

    ``scenes``: what the scenes hold, by panorama path, stored as the file's ``/scenes`` (the
    built-in benchmark passes its recipe's layouts, for its oracle); real panoramas have none.
    An ``out_path`` made before with the same settings from the same files is left as it is
    (:class:`AlreadyDone`); one made otherwise is refused unless ``overwrite``.
    """
    start = time.monotonic()
    pano_root, out_path = Path(pano_root), Path(out_path)
    with preparing(out_path):
        return _prepare(pano_root, out_path, config, quiet, scenes or {}, overwrite, start)


def _prepare(
    pano_root: Path,
    out_path: Path,
    config: Sun360Config,
    quiet: bool,
    scenes: dict[str, Any],
    overwrite: bool,
    start: float,
) -> PrepareSummary | AlreadyDone:
    """:func:`prepare_sun360` once it holds the output's lock."""
    inventory = _inventory(pano_root, config, quiet)
    entries = inventory.entries
    extractor = build_extractor(
        config.backbone,
        config.weights,
        config.device,
        config.precision,
        config.seed,
        offline=config.offline,
        quiet=quiet,
        runtime=config.runtime,
        cache_dir=parts_dir_for(out_path) / "openvino-cache",
    )
    if extractor.in_worker and config.device != "cpu":
        note(f"--device {config.device}: the {config.backbone} features are computed on the CPU", quiet)
    manifest_path = manifest_path_for(out_path)
    manifest_sha = hashlib.sha256(manifest_bytes(entries)).hexdigest()
    inputs = {"manifest": manifest_sha, "weights": extractor.weights_sha256}
    done = finished_output(out_path, config.recorded(), inputs, overwrite, ignore=NOT_OUTPUT_OPTIONS)
    if done is not None:
        if not manifest_path.is_file():
            write_manifest(manifest_path, entries)
        return done
    write_manifest(manifest_path, entries)
    grid = config.grid_spec()
    rows = shard_rows(len(entries), config.shard)
    # The runtime is pinned: features of torch and OpenVINO agree to cosine > 0.999, not to
    # the bit, and one file's features come from one runtime (its provenance says which).
    job = {
        "config": config.job_key(),
        "manifest_sha256": manifest_sha,
        "weights_sha256": extractor.weights_sha256,
        "runtime": extractor.runtime,
    }
    store = PartStore(out_path, job, restart=overwrite)
    todo = [r for r in rows if not store.done(r)]
    # every part still to render, then the whole file beside the parts
    per_instance = grid.shape[0] * grid.shape[1] * (2 * extractor.dim + 3 * config.thumbnails**2)
    check_free_space(out_path, per_instance * (len(todo) + len(rows)))
    tasks = [(r, pano_root / entries[r].path) for r in todo]
    _render_parts(store, tasks, grid, extractor, config, quiet)

    skipped = dict(inventory.skipped)
    for r in rows:
        reason = store.skip_reason(r)
        if reason is not None:
            skipped[entries[r].path] = reason
    kept = {s: [r for r in rows if entries[r].split == s and entries[r].path not in skipped] for s in SPLITS}
    if config.shard is None:  # a shard is a part of the split; lar prepare merge checks the whole
        sizes = {s: len(kept[s]) for s in SPLITS}
        check_split_sizes(pano_root, sizes, "usable panoramas", lambda: _unusable_advice(entries, rows, skipped))
    classes = sorted({e.category for e in entries})
    meta = _meta(config, grid, classes, extractor, manifest_sha, skipped)
    meta.scenes = dict(scenes)
    if config.shard is not None:
        meta.extra["shard"] = {"index": config.shard[0], "count": config.shard[1], "rows": kept}
    labels = {s: [classes.index(entries[r].category) for r in kept[s]] for s in SPLITS}
    ids = {s: [entries[r].path for r in kept[s]] for s in SPLITS}
    thumb = (config.thumbnails, config.thumbnails) if config.thumbnails else None
    write_instances(out_path, meta, thumb, labels, ids, lambda s, i: store.load(kept[s][i]), quiet)
    store.remove()
    sizes = {s: len(kept[s]) for s in SPLITS}
    return PrepareSummary(out_path, manifest_path, sizes, skipped, len(rows) - len(todo), time.monotonic() - start)


def _unusable_advice(entries: list[Entry], rows: list[int], skipped: dict[str, str]) -> str:
    """What to do when panoramas that cannot be decoded leave too few: they are named, since
    the user has to replace or remove them (the finished ones are kept for the rerun)."""
    bad = [entries[r].path for r in rows if entries[r].path in skipped]
    first = f"{bad[0]}: {skipped[bad[0]]}"
    return f"{len(bad)} panorama(s) cannot be used (first {first}); replace or remove them and rerun with --overwrite"


def _render_parts(
    store: PartStore,
    tasks: list[tuple[int, Path]],
    grid: GridSpec,
    extractor: FeatureExtractor,
    config: Sun360Config,
    quiet: bool,
) -> None:
    """Render, featurise and save every task; CNN inference here overlaps the workers."""
    spec = RenderSpec(
        grid, config.fov_deg, config.view_size, config.thumbnails, extractor if extractor.in_worker else None
    )
    workers = config.workers
    if workers is None:
        workers = default_workers(extractor, config.device)
    # closing: an interruption here (Ctrl-C during the CNN) stops the workers now, not at exit
    with contextlib.closing(rendered_stream(spec, tasks, workers)) as stream:
        done = featurised(stream, extractor, config.batch_size)
        for result, feats in progress(done, total=len(tasks), desc="panoramas", quiet=quiet):
            if result.error:
                store.save_skip(result.row, result.error)
                continue
            store.save(result.row, feats.reshape(*grid.shape, -1).astype(np.float16), result.thumbs)


def _meta(
    config: Sun360Config,
    grid: GridSpec,
    classes: list[str],
    extractor: FeatureExtractor,
    manifest_sha: str,
    skipped: dict[str, str],
) -> ViewGridMeta:
    """The file's metadata: the paper's episode setting plus how the features were made."""
    return ViewGridMeta(
        dataset=config.dataset,
        grid=grid,
        classes=classes,
        feature_dim=extractor.dim,
        motions=config.motions(),  # --moves: the paper's 5 x 7 block unless told otherwise
        default_T=config.steps,
        proprio_axis="elevation",
        backbone=extractor.name,
        weights_sha256=extractor.weights_sha256,
        fov_deg=config.fov_deg,
        view_size=(config.view_size, config.view_size),
        provenance=provenance(config.recorded(), {"manifest": manifest_sha, "weights": extractor.weights_sha256}),
        extra={
            "weights": extractor.weights_label,
            "runtime": extractor.runtime_label,
            "manifest_sha256": manifest_sha,
            "skipped": dict(sorted(skipped.items())),
        },
    )
