"""In-memory view grids of random features for the benchmarks: no file to prepare, any size."""

from __future__ import annotations

import numpy as np

from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta


def random_panorama_grid(
    instances: int, features: int, classes: int, T: int, seed: int = 0
) -> tuple[SplitData, ViewGridMeta]:
    """``instances`` scenes of random float16 features on SUN360's layout: 12 x 12 poses,
    azimuth wrapped, elevation clamped, the 5 x 7 block of moves, random labels."""
    rng = np.random.default_rng(seed)
    meta = ViewGridMeta(
        "bench",
        GridSpec(tuple(range(12)), tuple(range(12)), False, True),
        [f"c{i}" for i in range(classes)],
        features,
        block_motions(2, 3),
        T,
    )
    split = SplitData(
        rng.normal(size=(instances, 12, 12, features)).astype(np.float16),
        rng.integers(0, classes, instances),
        [str(i) for i in range(instances)],
    )
    return split, meta
