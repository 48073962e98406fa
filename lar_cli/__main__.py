"""``python -m lar_cli`` runs the CLI, for trees that are not installed."""

from lar_cli.cli.main import main

main()
