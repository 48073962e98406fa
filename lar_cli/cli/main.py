"""The ``lar`` entry point: one group, one module per command."""

from __future__ import annotations

import click

from lar_cli import __version__
from lar_cli.cli import docs, info, prepare, reproduce, show, train, tune
from lar_cli.cli import eval as eval_cmd
from lar_cli.cli.common import LarGroup
from lar_cli.core.processes import terminate_like_ctrl_c


@click.group("lar", cls=LarGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="lar")
def cli() -> None:
    """lar: active visual recognition on view grids (Jayaraman & Grauman, ECCV 2016)."""


cli.add_command(info.command)
cli.add_command(prepare.group)
cli.add_command(train.command)
cli.add_command(eval_cmd.command)
cli.add_command(show.command)
cli.add_command(reproduce.command)
cli.add_command(tune.command)
cli.add_command(docs.group)


def main() -> None:
    """Console-script entry point; SIGTERM stops a command as cleanly as Ctrl-C does."""
    terminate_like_ctrl_c()
    cli()
