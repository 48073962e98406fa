"""Small view-grid files for the training tests (each written once per test module)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lar_cli.data.motions import block_motions
from lar_cli.data.synthetic import split_sizes, write_synthetic_viewgrid
from lar_cli.data.viewgrid import SPLITS, GridSpec, SplitData, ViewGridMeta, write_viewgrid

# Enough epochs to see learning and early stopping, few enough for a fast suite.
FAST = ("max_epochs=4", "hidden=16", "motion_dim=4", "batch_size=8", "val_starts=2", "min_epoch_episodes=1")
# How lar eval's rows name runs trained with FAST: their options that are not the defaults, by key.
FAST_OPTIONS = "batch_size=8, hidden=16, max_epochs=4, min_epoch_episodes=1, motion_dim=4, val_starts=2"
# Enough to learn where to look on the one-row benchmark at the default step size and epoch
# length (128 episodes a step, 2048 an epoch): about 1.5 s a run on one CPU core.
BUDGET = ("max_epochs=8", "hidden=32", "motion_dim=8", "val_starts=4")


def tiny_benchmark(folder: Path) -> Path:
    """60 instances, 3 classes, a 4x6 grid, 16-d features: trains in well under a second.

    Benchmark version 1: the training tests' expectations were measured on it."""
    return write_synthetic_viewgrid(
        folder / "tiny.h5", instances=60, classes=3, grid=(4, 6), dim=16, seed=0, quiet=True, version=1
    )


def one_row_benchmark(folder: Path, instances: int = 240, classes: int = 4, dim: int = 16, seed: int = 0) -> Path:
    """A view grid where only elevation row 0 tells the class: a policy must learn where to look.

    5 elevations x 3 azimuths, both axes wrapping, moves (d_elev, d_azim) in {-2..2} x {-1..1}:
    from every row exactly one d_elev reaches row 0, so a random move finds it one time in five,
    while an agent that reads its elevation (proprioception) or the row's own background can
    always get there in one move. Row 0 shows the class's prototype; every other row shows a
    row-specific background, the same for every class. Start poses are uniform, so 4 in 5
    episodes start on an uninformative row.
    """
    n_elev, n_azim = 5, 3
    rng = np.random.default_rng(seed)
    prototypes = rng.normal(size=(classes, dim))
    backgrounds = rng.normal(size=(n_elev, dim))
    labels = rng.permutation(np.arange(instances) % classes)
    feats = np.broadcast_to(backgrounds[None, :, None, :], (instances, n_elev, n_azim, dim)).copy()
    feats[:, 0] = prototypes[labels][:, None, :]
    feats += 0.5 * rng.normal(size=feats.shape)
    grid = GridSpec(tuple(range(0, 360, 360 // n_elev)), tuple(range(0, 360, 360 // n_azim)), True, True)
    path = folder / "one-row.h5"
    write_split_features(path, "one-row", feats, labels, grid, block_motions(2, 1))
    return path


def pointer_benchmark(folder: Path, instances: int = 240, classes: int = 4, dim: int = 16, seed: int = 0) -> Path:
    """A view grid where only what is seen tells where to look: one view names the class, every
    other view points to it.

    1 elevation x 7 azimuths (wrapping), moves d_azim in -3..3, so every cell is one move from
    every other. Each scene hides its class's prototype at a random azimuth; every other view
    shows the arrow of its offset to that cell, the same for every class. From anywhere, one
    move that follows the arrow finds the class; no move is better than another without looking
    (start and class cell are uniform), so a content-blind policy finds it 2 times in 7.
    """
    n_azim = 7
    rng = np.random.default_rng(seed)
    prototypes, arrows = rng.normal(size=(classes, dim)), rng.normal(size=(n_azim, dim))
    labels = rng.permutation(np.arange(instances) % classes)
    target = rng.integers(0, n_azim, size=instances)
    offsets = (target[:, None] - np.arange(n_azim)[None, :]) % n_azim  # (N, A): 0 on the class's cell
    feats = arrows[offsets][:, None]  # (N, 1, A, F)
    feats[np.arange(instances), 0, target] = prototypes[labels]
    feats += 0.3 * rng.normal(size=feats.shape)
    grid = GridSpec((0,), tuple(range(0, 360, 360 // n_azim))[:n_azim], False, True)
    path = folder / "pointer.h5"
    write_split_features(path, "pointer", feats, labels, grid, block_motions(0, 3))
    return path


def write_split_features(
    path: Path, dataset: str, feats: np.ndarray, labels: np.ndarray, grid: GridSpec, motions: np.ndarray, T: int = 2
) -> Path:
    """Write (N, n_elev, n_azim, F) features as a view grid, split in order by ``split_sizes``."""
    classes = int(labels.max()) + 1
    meta = ViewGridMeta(
        dataset,
        grid,
        [f"class_{c}" for c in range(classes)],
        feats.shape[-1],
        motions,
        default_T=T,
        proprio_axis="elevation",
    )
    sizes, splits, start = split_sizes(len(labels)), {}, 0
    for name in SPLITS:
        part = slice(start, start + sizes[name])
        ids = [f"{dataset}/{i:04d}" for i in range(part.start, part.stop)]
        splits[name] = SplitData(feats[part].astype(np.float16), labels[part].astype(np.int64), ids)
        start += sizes[name]
    write_viewgrid(path, meta, splits)
    return path


def one_row_scenes(folder: Path, instances: int = 240, latent: int = 6, dim: int = 16, seed: int = 0) -> Path:
    """A view grid for the look-around task where the views of one row carry the whole scene.

    5 elevations x 3 azimuths, both wrapping, moves {-2..2} x {-1..1} (as
    :func:`one_row_benchmark`). Each scene is a latent vector z of ``latent`` numbers; every view
    of row 0 shows A z, so one of them tells every view of the grid; a view of row e > 0 shows the
    row's background plus b_e (u_e . z), one number about z. Completing the grid therefore needs
    a row-0 view: from every row one move (the d_elev that reaches row 0) gets there, which an
    agent that reads its elevation can always take and a random move takes one time in five.
    Views do not depend on the azimuth, so completing in the episode's frame costs nothing.
    """
    n_elev, n_azim = 5, 3
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(instances, latent))
    a = rng.normal(size=(latent, dim)) / np.sqrt(latent)
    backgrounds = rng.normal(size=(n_elev, dim))
    u, b = rng.normal(size=(n_elev, latent)) / np.sqrt(latent), rng.normal(size=(n_elev, dim))
    rows = backgrounds[None] + (z @ u.T)[:, :, None] * b[None]  # (N, E, F)
    rows[:, 0] = z @ a
    feats = np.broadcast_to(rows[:, :, None, :], (instances, n_elev, n_azim, dim)).copy()
    feats += 0.05 * rng.normal(size=feats.shape)
    labels = np.zeros(instances, dtype=np.int64)  # the look-around task reads no label
    grid = GridSpec(tuple(range(0, 360, 360 // n_elev)), tuple(range(0, 360, 360 // n_azim)), True, True)
    path = folder / "one-row-scenes.h5"
    write_split_features(path, "one-row-scenes", feats, labels, grid, block_motions(2, 1))
    return path


def one_scene(folder: Path, instances: int = 30, dim: int = 12, seed: int = 0) -> Path:
    """The same scene ``instances`` times, every view of its 3 x 4 grid distinct (azimuth wraps,
    elevation does not): a decoder can learn it by heart, and from its first view alone tell
    which way round the episode's frame is."""
    rng = np.random.default_rng(seed)
    scene = rng.normal(size=(3, 4, dim))
    feats = np.broadcast_to(scene[None], (instances, 3, 4, dim)).copy()
    labels = np.zeros(instances, dtype=np.int64)
    grid = GridSpec((-30.0, 0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True)
    path = folder / "one-scene.h5"
    write_split_features(path, "one-scene", feats, labels, grid, block_motions(1, 1))
    return path
