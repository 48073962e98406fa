"""The move sets a view-grid file declares (its ``motions``): relative (d_elev, d_azim) steps.

They belong to the data: a converter chooses the moves of its dataset (SUN360's 5 x 7 block, a
turntable's steps along one axis) and the file records them for every method to use.
"""

from __future__ import annotations

import numpy as np


def block_motions(max_d_elev: int, max_d_azim: int) -> np.ndarray:
    """All moves (d_elev, d_azim) in a centred block; SUN360's 5x7 block is ``(2, 3)``."""
    elev, azim = np.meshgrid(
        np.arange(-max_d_elev, max_d_elev + 1), np.arange(-max_d_azim, max_d_azim + 1), indexing="ij"
    )
    return np.stack([elev.ravel(), azim.ravel()], axis=1).astype(np.int64)


def axis_motions(max_step: int) -> np.ndarray:
    """Moves along the azimuth axis only (a one-axis turntable such as GERMS), stay included."""
    return block_motions(0, max_step)
