"""``lar prepare sun360 PANO_ROOT OUT.h5``: panoramas to a view grid of CNN features (12 x 12 by default)."""

from __future__ import annotations

from pathlib import Path

import click

from lar_cli.cli.common import device_option, overwrite_option, parse_size, quiet_option
from lar_cli.core.errors import LarError
from lar_cli.data.features import RUNTIMES
from lar_cli.data.outputs import AlreadyDone
from lar_cli.data.projection import ELEVATION_MODES
from lar_cli.data.sun360 import (
    PrepareSummary,
    Sun360Config,
    parse_categories,
    parse_shard,
    prepare_sun360,
)
from lar_cli.data.synthetic import recipe_scenes

_DEFAULT = Sun360Config()


def _grid(text: str) -> tuple[int, int]:
    try:
        n_elev, n_azim = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise LarError(f"--grid must look like 12x12 (elevations x azimuths), got '{text}'") from None
    return n_elev, n_azim


def report(summary: PrepareSummary) -> str:
    """The few lines a user wants after a run: where, how many, what was left out and why."""
    sizes = ", ".join(f"{split} {n}" for split, n in summary.sizes.items())
    lines = [f"wrote {summary.out_path} ({sizes}) in {summary.seconds:.1f} s", f"manifest: {summary.manifest_path}"]
    if summary.resumed:
        lines.append(f"resumed: {summary.resumed} panoramas were already done")
    folders = {path: reason for path, reason in summary.skipped.items() if path.endswith("/")}
    files = {path: reason for path, reason in summary.skipped.items() if path not in folders}
    for what, left_out in (("category folder(s)", folders), ("file(s)", files)):
        if left_out:
            lines.append(f"left out {len(left_out)} {what}:")
            lines += [f"  {path}: {reason}" for path, reason in sorted(left_out.items())]
    return "\n".join(lines)


@click.command("sun360")
@click.argument("pano_root", type=click.Path(file_okay=False))
@click.argument("out", type=click.Path(dir_okay=False))
@click.option(
    "--grid",
    "grid",
    default="12x12",
    show_default=True,
    help="ELEVxAZIM views: the azimuths evenly cover 360 deg and wrap; the elevations as --elevations says"
    " (the paper's 12 x 12 grid of 30 deg steps, both axes wrapping).",
)
@click.option(
    "--elevations",
    type=click.Choice(ELEVATION_MODES),
    default=_DEFAULT.elevations,
    show_default=True,
    help="wrap: the elevations evenly cover 360 deg, continuing over the poles, and wrap (the paper's);"
    " clamp: evenly spaced strictly inside -90..90 deg (4: -67.5, -22.5, 22.5, 67.5), and the camera"
    " stops at the top and bottom rows (the look-around papers').",
)
@click.option(
    "--moves",
    default="x".join(map(str, _DEFAULT.moves)),
    show_default=True,
    metavar="ExA",
    help="The block of moves the file declares, odd sizes centred on staying put: 5x7 is d_elev in -2..2"
    " and d_azim in -3..3 (the paper's), 3x5 is -1..1 x -2..2 (the look-around papers').",
)
@click.option(
    "--steps",
    type=int,
    default=_DEFAULT.steps,
    show_default=True,
    metavar="T",
    help="The file's default episode length (default_T), what lar train uses unless told otherwise.",
)
@click.option(
    "--fov",
    "fov_deg",
    type=float,
    default=_DEFAULT.fov_deg,
    show_default=True,
    help="Horizontal field of view of a view, degrees.",
)
@click.option(
    "--view-size",
    type=int,
    default=_DEFAULT.view_size,
    show_default=True,
    help="Rendered view size in pixels (square).",
)
@click.option(
    "--backbone",
    default=_DEFAULT.backbone,
    show_default=True,
    help="googlenet, any torchvision classifier, hog or pixels.",
)
@click.option(
    "--weights",
    default=None,
    help="Weight file, or 'random'; default: torchvision's ImageNet file in the torch hub cache, "
    "downloaded there once if missing (hash checked).",
)
@click.option(
    "--offline",
    is_flag=True,
    help="Never download weights (LAR_OFFLINE=1 does the same): a missing file is an error.",
)
@click.option(
    "--precision",
    type=click.Choice(["auto", "bf16", "fp32"]),
    default="auto",
    show_default=True,
    help="auto: bf16 where the hardware is fast at it.",
)
@click.option(
    "--runtime",
    type=click.Choice(RUNTIMES),
    default=_DEFAULT.runtime,
    show_default=True,
    help="What runs the CNN; auto: OpenVINO on the CPU when installed (pip install 'lar[openvino]'), else torch.",
)
@click.option(
    "--thumbnails",
    type=int,
    default=0,
    show_default=True,
    help="Also store views at SIZE x SIZE (0: none).",
)
@click.option(
    "--split",
    "train_fraction",
    type=float,
    default=_DEFAULT.train_fraction,
    show_default=True,
    help="Train (+val) fraction; the rest is test.",
)
@click.option(
    "--val",
    "val_fraction",
    type=float,
    default=_DEFAULT.val_fraction,
    show_default=True,
    help="Fraction of the training part held out for validation.",
)
@click.option(
    "--seed",
    type=int,
    default=_DEFAULT.seed,
    show_default=True,
    help="Fixes the split (and random weights).",
)
@click.option(
    "--batch-size",
    type=int,
    default=_DEFAULT.batch_size,
    show_default=True,
    help="Views per CNN batch.",
)
@click.option(
    "--workers",
    type=int,
    default=None,
    help="Decoding/projection processes (0: in-process; default: by backbone).",
)
@device_option("the CNN (HOG and pixels run on the CPU)")
@click.option(
    "--shard",
    default=None,
    help="K/N: prepare every N-th panorama only (join with lar prepare merge).",
)
@click.option(
    "--manifest",
    type=click.Path(dir_okay=False),
    default=None,
    help="Reproduce the panoramas and split of this manifest.",
)
@click.option(
    "--categories",
    default=None,
    metavar="A,B,...|FILE",
    help="Only these categories (folder names): comma-separated, or a file with one a line.",
)
@click.option(
    "--min-per-category",
    type=int,
    default=_DEFAULT.min_per_category,
    show_default=True,
    help="Leave out categories with fewer usable panoramas (0: keep all).",
)
@click.option(
    "--dataset",
    default=_DEFAULT.dataset,
    show_default=True,
    help="Dataset name recorded in the file.",
)
@overwrite_option
@quiet_option
def command(
    pano_root: str,
    out: str,
    grid: str,
    moves: str,
    shard: str | None,
    categories: str | None,
    overwrite: bool,
    quiet: bool,
    **options,
) -> None:
    """Render every panorama below PANO_ROOT as a grid of views, extract a feature per view and
    write the view-grid file OUT (plus OUT.manifest.csv). A category is a folder that holds
    images, at any depth (PANO_ROOT/beach/ or PANO_ROOT/outdoor/beach/). Rerun the same
    command after an interruption to resume; once OUT is finished, the same command reports it
    done, and other options are refused unless --overwrite.

    \b
    Examples:
      lar prepare sun360 pano1024x512/ sun360.h5                       # the paper's 12 x 12 GoogLeNet grid
      lar prepare sun360 pano1024x512/ sun360.h5 --categories lists/paper26.txt
      lar prepare sun360 panos/ hog.h5 --backbone hog --view-size 64 --thumbnails 32
      lar prepare sun360 pano1024x512/ part1.h5 --shard 1/4            # then lar prepare merge
      lar prepare sun360 pano1024x512/ again.h5 --manifest sun360.manifest.csv   # the same split
      # the look-around papers' setting: 4 x 8 views, elevations clamped, 3 x 5 moves, T = 4
      lar prepare sun360 panos/ la.h5 --grid 4x8 --elevations clamp --moves 3x5 --steps 4 --thumbnails 32 --backbone hog
    """
    config = Sun360Config(
        grid=_grid(grid),
        moves=parse_size(moves, "--moves"),
        shard=parse_shard(shard) if shard else None,
        categories=parse_categories(categories) if categories is not None else None,
        **options,
    )
    scenes = recipe_scenes(pano_root)  # the built-in benchmark's panoramas record their layouts
    summary = prepare_sun360(Path(pano_root), Path(out), config, quiet=quiet, scenes=scenes, overwrite=overwrite)
    click.echo(summary.message() if isinstance(summary, AlreadyDone) else report(summary))
