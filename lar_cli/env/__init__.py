"""The environment of moves on a view grid: batched episodes as tensor operations."""

from lar_cli.env.viewgrid_env import ViewGridEnv, block_motions, axis_motions

__all__ = ["ViewGridEnv", "block_motions", "axis_motions"]
