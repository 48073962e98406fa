"""Shards: ``--shard K/N`` renders every N-th manifest row; :func:`merge_shards` interleaves
the N files back into the file a single run would have written."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.provenance import provenance, sha256_file
from lar_cli.data.outputs import AlreadyDone, check_free_space, check_split_sizes, finished_output, preparing
from lar_cli.data.viewgrid import SPLITS, ViewGrid, ViewGridMeta, decode_bytes, open_viewgrid, write_instances


def parse_shard(text: str) -> tuple[int, int]:
    """``K/N`` -> (K, N) with 1 <= K <= N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise LarError(f"--shard must look like K/N (e.g. 2/8), got '{text}'") from None
    if not 1 <= k <= n:
        raise LarError(f"--shard {text}: K must be between 1 and N")
    return k, n


def shard_rows(n_rows: int, shard: tuple[int, int] | None) -> list[int]:
    """Manifest rows one job renders: all of them, or every N-th one for shard K/N."""
    if shard is None:
        return list(range(n_rows))
    k, n = shard
    return [i for i in range(n_rows) if i % n == k - 1]


def merge_shards(
    shard_paths: list[Path], out_path: Path, quiet: bool = False, overwrite: bool = False
) -> dict[str, int] | AlreadyDone:
    """Join the files of ``--shard 1/N`` .. ``N/N`` into the file one run would have written;
    its split sizes, or :class:`AlreadyDone` when ``out_path`` was merged from these shards."""
    out_path = Path(out_path)
    with preparing(out_path):
        return _merge(shard_paths, out_path, quiet, overwrite)


def _merge(shard_paths: list[Path], out_path: Path, quiet: bool, overwrite: bool) -> dict[str, int] | AlreadyDone:
    """:func:`merge_shards` once it holds the output's lock."""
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
    config = json.loads(first.provenance.get("config", "{}"))
    config["shard"] = None
    inputs = {g.path.name: sha256_file(g.path) for g in grids}
    done = finished_output(out_path, config, inputs, overwrite)
    if done is not None:
        return done
    # Global manifest row -> (shard, position in that shard), split by split.
    where = {
        s: sorted((row, k, i) for k, info in enumerate(infos) for i, row in enumerate(info["rows"][s])) for s in SPLITS
    }
    sizes = {s: len(where[s]) for s in SPLITS}
    advice = "the panoramas each shard could not use are its 'skipped' (lar info SHARD.h5): replace or remove them"
    check_split_sizes(out_path, sizes, "usable panoramas", advice)
    meta = replace(first, extra=_merged_extra(grids), provenance=provenance(config, inputs))
    handles = [h5py.File(g.path, "r") for g in grids]
    try:
        labels = {s: [int(handles[k][s]["labs"][i]) for _, k, i in where[s]] for s in SPLITS}
        ids = {s: [decode_bytes(handles[k][s]["ids"][i]) for _, k, i in where[s]] for s in SPLITS}
        thumb = tuple(handles[0]["train"]["views"].shape[3:5]) if grids[0].has_views else None
        arrays_of = [handles[0]["train"][key] for key in ("feats", "views") if key in handles[0]["train"]]
        per_instance = sum(int(np.prod(d.shape[1:])) * d.dtype.itemsize for d in arrays_of)
        check_free_space(out_path, per_instance * sum(sizes.values()))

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
    return sizes


def _merged_extra(grids: list[ViewGrid]) -> dict[str, Any]:
    """The first shard's ``extra`` less its shard info, with every shard's skipped files and
    the runtimes that computed the features."""
    skipped: dict[str, str] = {}
    for grid in grids:
        skipped.update(grid.meta.extra["skipped"])
    extra = {k: v for k, v in grids[0].meta.extra.items() if k != "shard"}
    extra["skipped"] = dict(sorted(skipped.items()))
    # Shards may run on different machines (torch on a GPU node, OpenVINO on a CPU one): their
    # features agree closely, and the merged file names every runtime that computed them.
    runtimes = sorted({g.meta.extra["runtime"] for g in grids if "runtime" in g.meta.extra})
    if runtimes:
        extra["runtime"] = " + ".join(runtimes)
    return extra


def _check_same_job(first: ViewGridMeta, first_has_views: bool, grid: ViewGrid) -> None:
    """Shards of one job share the manifest, the grid (its angles and wrapping: --elevations),
    the moves and episode length (--moves, --steps), the backbone and its weights."""
    meta = grid.meta
    same = (
        "classes",
        "grid",
        "default_T",
        "feature_dim",
        "backbone",
        "weights_sha256",
        "fov_deg",
        "view_size",
        "dataset",
    )
    for key in same:
        if getattr(meta, key) != getattr(first, key):
            raise file_error(grid.path, f"{key} differs from the first shard's: not the same job")
    if not np.array_equal(meta.motions, first.motions):
        raise file_error(grid.path, "motions differ from the first shard's: not the same job")
    if grid.has_views != first_has_views:
        raise file_error(grid.path, "thumbnails differ from the first shard's: not the same job")
    if meta.extra.get("manifest_sha256") != first.extra.get("manifest_sha256"):
        raise file_error(grid.path, "made from another manifest than the first shard's")
