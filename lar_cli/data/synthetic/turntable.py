"""The built-in GERMS-like turntable set, in the MATLAB layout that ``lar prepare germs`` reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from lar_cli.core.provenance import atomic_path
from lar_cli.data.synthetic.features_only import LATEST, check_version

# GERMS has 136 objects. The built-in set keeps 24: at 136, validating 136 videos every epoch and
# training about twice as many epochs made each neural run 2-3x longer, which would take
# `lar reproduce` past its 10 minutes on a 2-core machine (docs/benchmark.md).
OBJECTS = 24


def synthetic_turntable(
    objects: int = OBJECTS,
    videos: int = 6,
    dim: int = 128,
    seed: int = 0,
    noise: float = 0.6,
    version: int = LATEST,
) -> dict[str, dict[str, np.ndarray]]:
    """GERMS-like frames per split: features, joint angle (deg), 1-based label, track id.

    Objects come in families that share their overall look; each object shows a distinctive
    facet only around one arm angle, and each video sweeps part of the arm's range, so some
    angles are never seen in a video. Half of each object's videos are for training. From
    version 2 on, away from the facet an object also shows which way it lies (one look shared
    by all objects, signed by the side and fading with the distance, the way a toy's flank
    tells which way its face is), so what a view shows tells which way to turn.
    """
    check_version(version)
    rng = np.random.default_rng(seed)
    family = np.arange(objects) // 3
    family_look = rng.normal(size=(family.max() + 1, dim)) / np.sqrt(dim) * 3.0
    facet = rng.normal(size=(objects, dim)) / np.sqrt(dim) * 3.0
    facet_angle = rng.uniform(-150, 150, size=objects)
    flank = np.random.default_rng([seed, 1]).normal(size=dim) / np.sqrt(dim) * 3.0
    splits: dict[str, dict[str, list]] = {
        s: {"data": [], "joints": [], "labels": [], "track": []} for s in ("train", "test")
    }
    track = 0
    for obj in range(objects):
        for video in range(videos):
            split = "train" if video < videos // 2 else "test"
            start = rng.uniform(-180, -60)
            stop = rng.uniform(60, 180)
            n_frames = int(rng.integers(40, 80))
            angles = np.sort(rng.uniform(start, stop, size=n_frames))
            seen = np.exp(-0.5 * ((angles - facet_angle[obj]) / 25.0) ** 2)[:, None]
            frames = family_look[family[obj]] + seen * facet[obj] + noise * rng.normal(size=(n_frames, dim))
            if version >= 2:
                side = np.clip((facet_angle[obj] - angles) / 90.0, -1.0, 1.0)[:, None]
                frames += side * (1 - seen) * flank
            rec = splits[split]
            rec["data"].append(frames.astype(np.float32))
            rec["joints"].append(angles[:, None])
            rec["labels"].append(np.full((n_frames, 1), obj + 1, dtype=np.int32))
            rec["track"].append(np.full((n_frames, 1), track, dtype=np.int32))
            track += 1
    return {s: {k: np.concatenate(v) for k, v in rec.items()} for s, rec in splits.items()}


def write_synthetic_germs(
    out_dir: str | Path, objects: int = OBJECTS, dim: int = 128, seed: int = 0, version: int = LATEST
) -> Path:
    """Write ``OUT/germs/{train,test}.mat`` (MATLAB v5) in the layout ``lar prepare germs`` reads."""
    root = Path(out_dir) / "germs"
    root.mkdir(parents=True, exist_ok=True)
    names = np.array([f"toy_{i:03d}" for i in range(objects)], dtype=object)
    for split, arrays in synthetic_turntable(objects=objects, dim=dim, seed=seed, version=version).items():
        with atomic_path(root / f"{split}.mat") as tmp:
            scipy.io.savemat(tmp, {**arrays, "names": names}, format="5", do_compression=False)
    return root
