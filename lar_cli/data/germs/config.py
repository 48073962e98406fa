"""The options of ``lar prepare germs`` and the checks that need no file."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lar_cli.core.errors import LarError


@dataclass(frozen=True)
class GermsConfig:
    """Every choice ``lar prepare germs`` makes; recorded verbatim in the output's provenance."""

    bins: int = 12
    val_videos: int | None = None  # per object; None: 1, or 0 when a val source is given
    seed: int = 0
    label_base: str = "auto"  # "auto" (1 for .mat, 0 for pickle), "0" or "1"
    allow_pickle: bool = False
    degrees_per_unit: float = 1.0  # joint units -> degrees (raw servo counts need a factor)
    wrap: str = "auto"  # "auto" (only a full circle wraps), "yes" or "no"
    max_step: int = 3
    default_T: int = 3
    dataset: str = "germs"  # the name recorded in the file and shown in results tables


def check_config(config: GermsConfig) -> None:
    """Reject option values that cannot describe a GERMS grid, before any file is read."""
    if config.bins < 2:
        raise LarError(f"--bins must be at least 2 (got {config.bins})")
    if not 1 <= config.max_step < config.bins:
        raise LarError(f"--max-step must be between 1 and bins-1={config.bins - 1} (got {config.max_step})")
    if config.val_videos is not None and config.val_videos < 0:
        raise LarError(f"--val-videos must be 0 or more (got {config.val_videos})")
    if not (np.isfinite(config.degrees_per_unit) and config.degrees_per_unit > 0):
        raise LarError(f"--degrees-per-unit must be a positive number (got {config.degrees_per_unit})")
    if config.label_base not in ("auto", "0", "1"):
        raise LarError(f"--label-base must be auto, 0 or 1 (got {config.label_base})")
    if config.wrap not in ("auto", "yes", "no"):
        raise LarError(f"--wrap must be auto, yes or no (got {config.wrap})")
    if config.default_T < 1:
        raise LarError(f"default_T must be at least 1 (got {config.default_T})")
