"""The environment of moves on a view grid: batched episodes as tensor operations."""

from lar_cli.env.viewgrid_env import ViewGridEnv

__all__ = ["ViewGridEnv"]
