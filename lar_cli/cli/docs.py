"""``lar docs refresh``: rewrite the documentation's generated tables from their sources."""

from __future__ import annotations

import sys

import click


@click.group("docs")
def group() -> None:
    """The documentation's generated tables (for developers of lar, in a checkout)."""


@group.command("refresh")
@click.option("--root", type=click.Path(file_okay=False), default=".", show_default=True, help="The repository.")
@click.option("--check", is_flag=True, help="Write nothing; exit 1 if a table is out of date.")
def refresh(root: str, check: bool) -> None:
    """Regenerate every options table (from the config dataclasses) and every results table
    (from the results.json its marker names) of README.md and docs/*.md.

    \b
    Examples:
      lar docs refresh            # after changing an option, or a results.json
      lar docs refresh --check    # what CI asks: is every table what its source gives?
    """
    from lar_cli.app.docs import DOCUMENTS, refresh_documents  # torch: only when run

    changed = refresh_documents(root, check)
    for path in changed:
        click.echo(f"{path}: {'out of date' if check else 'rewritten'}")
    if not changed:
        click.echo(f"every generated table of {', '.join(DOCUMENTS)} is up to date")
    if check and changed:
        sys.exit(1)
