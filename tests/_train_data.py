"""A tiny built-in benchmark file for the training tests (written once per test module)."""

from __future__ import annotations

from pathlib import Path

from lar_cli.data.synthetic import write_synthetic_viewgrid

# Enough epochs to see learning and early stopping, few enough for a fast suite.
FAST = ("max_epochs=4", "hidden=16", "motion_dim=4", "batch_size=8", "val_starts=2", "min_epoch_episodes=1")


def tiny_benchmark(folder: Path) -> Path:
    """60 instances, 3 classes, a 4x6 grid, 16-d features: trains in well under a second."""
    return write_synthetic_viewgrid(
        folder / "tiny.h5", instances=60, classes=3, grid=(4, 6), dim=16, seed=0, quiet=True
    )
