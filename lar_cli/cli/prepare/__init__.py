"""``lar prepare ...``: build view-grid files (synthetic benchmark, SUN360, GERMS, merges)."""

from __future__ import annotations

import click

from lar_cli.cli.common import LarGroup


@click.group("prepare", cls=LarGroup)
def group() -> None:
    """Turn raw data into view-grid HDF5 files."""



from lar_cli.cli.prepare import germs  # noqa: E402 - the group must exist before its commands

group.add_command(germs.command)
