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

One job per module: ``inventory`` (scan, categories, splits, manifest), ``rendering`` (decode,
project, the worker stream), ``parts`` (the resumable part store), ``job`` (the options and
``prepare_sun360``), ``shards`` (``--shard`` and merging).
"""

from lar_cli.data.sun360.inventory import (
    CategoryFolder,
    Entry,
    Inventory,
    assign_splits,
    find_category_folders,
    manifest_path_for,
    parse_categories,
    read_manifest,
    scan_panoramas,
    select_categories,
    write_manifest,
)
from lar_cli.data.sun360.job import PrepareSummary, Sun360Config, prepare_sun360
from lar_cli.data.sun360.parts import PartStore
from lar_cli.data.sun360.rendering import (
    PanoramaError,
    Rendered,
    RenderSpec,
    default_workers,
    featurised,
    load_panorama,
    render,
    rendered_stream,
)
from lar_cli.data.sun360.shards import merge_shards, parse_shard

__all__ = [
    "CategoryFolder",
    "Entry",
    "Inventory",
    "PanoramaError",
    "PartStore",
    "PrepareSummary",
    "RenderSpec",
    "Rendered",
    "Sun360Config",
    "assign_splits",
    "default_workers",
    "featurised",
    "find_category_folders",
    "load_panorama",
    "manifest_path_for",
    "merge_shards",
    "parse_categories",
    "parse_shard",
    "prepare_sun360",
    "read_manifest",
    "render",
    "rendered_stream",
    "scan_panoramas",
    "select_categories",
    "write_manifest",
]
