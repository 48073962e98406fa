"""``lar show RUN_DIR``: a picture of the views a trained policy chose, step by step."""

from __future__ import annotations

import click

from lar_cli.cli.common import device_option


@click.command("show")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--instances", default=4, show_default=True, help="How many test instances to draw.")
@click.option("--seed", default=0, show_default=True, help="Picks the instances and their start poses.")
@click.option(
    "--out",
    default="views.png",
    show_default=True,
    type=click.Path(dir_okay=False),
    metavar="FILE.png",
    help="A file: the PNG picture to write.",
)
@device_option("the rollouts")
@click.option(
    "--method",
    default=None,
    help="A readout of the run's method to draw instead (e.g. oracle-moves on a random-recurrent run).",
)
@click.option(
    "--data",
    type=click.Path(dir_okay=False),
    help="The run's data file where it has moved (it must have the sha256 the run recorded).",
)
def command(
    run_dir: str, instances: int, seed: int, out: str, device: str, method: str | None, data: str | None
) -> None:
    """Draw, for a few test instances, the view chosen at each step, its place on the pose grid
    and the label believed after it (green when right, red when wrong); for a look-around run,
    the completion error after it and, where the run completes pixels, the grid completed after
    the last step beside the truth.

    The views are drawn from the thumbnails stored in the run's view-grid file (`lar prepare
    sun360 --thumbnails SIZE`; the built-in benchmark has them).

    Every method can be drawn from its run: the learned policies, the heuristic rows and, on the
    built-in benchmark v2, the oracle that knows where the objects are (--method oracle-moves on
    a random-recurrent run), which shows where looking well would go.

    \b
    Examples:
      lar show runs/la0 --instances 4 --out views.png
      lar show runs/rr0 --method oracle-moves --out oracle.png
      lar show runs/la0 --data /new/place/sun360.h5      # the data file has moved
    """
    from lar_cli.evaluation.pictures import show_run  # torch: only when run

    click.echo(f"wrote {show_run(run_dir, out, instances, seed, device, method, data)}")
