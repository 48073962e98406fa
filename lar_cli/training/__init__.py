"""Training of every method into a run directory: the driver and the shared epoch loop."""

from lar_cli.training.driver import train_run

__all__ = ["train_run"]
