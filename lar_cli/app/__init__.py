"""The jobs a user runs, over the methods and the evaluation: train one run (``train_run``) and
reproduce the whole table (``reproduce``). The CLI is a thin layer over these."""

from lar_cli.app.train import train_run

__all__ = ["train_run"]
