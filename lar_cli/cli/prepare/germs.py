"""``lar prepare germs SRC... OUT.h5``: GERMS per-frame features into a 1 x K view grid."""

from __future__ import annotations

import click

from lar_cli.cli.common import quiet_option
from lar_cli.data.germs import GermsConfig, prepare_germs


@click.command("germs")
@click.argument("sources", nargs=-1, required=True, type=click.Path(), metavar="SRC...")
@click.argument("out", type=click.Path(dir_okay=False), metavar="OUT.h5")
@click.option("--bins", default=GermsConfig.bins, show_default=True, help="Positions K along the rotation axis.")
@click.option("--val-videos", type=int, default=None,
              help="Train videos per object moved to val (default 1; 0 when a val source is given).")
@click.option("--seed", default=GermsConfig.seed, show_default=True, help="Seed of the val choice.")
@click.option("--label-base", type=click.Choice(["auto", "0", "1"]), default="auto", show_default=True,
              help="Label of the first object; auto: 1 for .mat, 0 for pickles.")
@click.option("--degrees-per-unit", type=float, default=GermsConfig.degrees_per_unit, show_default=True,
              help="Degrees per joint unit (1 when joints are degrees).")
@click.option("--wrap", type=click.Choice(["auto", "yes", "no"]), default="auto", show_default=True,
              help="Whether the axis wraps; auto: only when the angles cover the full circle.")
@click.option("--max-step", default=GermsConfig.max_step, show_default=True,
              help="Default moves: every step from -S to +S positions (stay included).")
@click.option("--allow-pickle", is_flag=True, help="Read pickles (unpickling can run code: trusted files only).")
@quiet_option
def command(sources: tuple[str, ...], out: str, bins: int, val_videos: int | None, seed: int, label_base: str,
            degrees_per_unit: float, wrap: str, max_step: int, allow_pickle: bool, quiet: bool) -> None:
    """Bin GERMS frames by joint angle into K positions, one instance per video.

    SRC are .mat (v5 or v7.3) or pickle files, or folders of them; the split (train, val, test)
    is read from the file or folder name. See docs/germs.md.
    """
    config = GermsConfig(bins=bins, val_videos=val_videos, seed=seed, label_base=label_base,
                         allow_pickle=allow_pickle, degrees_per_unit=degrees_per_unit, wrap=wrap,
                         max_step=max_step)
    summary = prepare_germs(sources, out, config, quiet=quiet)
    if not quiet:
        sizes = ", ".join(f"{split} {n}" for split, n in summary.sizes.items())
        click.echo(
            f"wrote {summary.out_path}: {summary.classes} objects, videos {sizes}; {summary.bins.bins} positions"
            f" of {summary.bins.width_deg:g} deg (wrap {summary.bins.wrap}), {summary.filled_fraction:.1%} filled"
        )
