"""``lar prepare ...``: build view-grid files (synthetic benchmark, SUN360, GERMS, merges)."""

from __future__ import annotations

import click

from lar_cli.cli.common import LarGroup
from lar_cli.cli.prepare import germs, synthetic


@click.group("prepare", cls=LarGroup)
def group() -> None:
    """Turn raw data into view-grid HDF5 files."""


group.add_command(synthetic.command)
group.add_command(germs.command)
