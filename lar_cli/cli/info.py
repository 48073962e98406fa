"""``lar info FILE.h5``: what a view-grid file holds and how it was made."""

from __future__ import annotations

import click

from lar_cli.data.viewgrid import describe, open_viewgrid


@click.command("info")
@click.argument("path", type=click.Path(dir_okay=False), metavar="FILE.h5")
def command(path: str) -> None:
    """Show shapes, classes, counts per split and provenance of the view-grid FILE.h5.

    \b
    Example:
      lar info sun360.h5
    """
    click.echo(describe(open_viewgrid(path)))
