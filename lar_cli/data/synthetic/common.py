"""What every version of the built-in benchmark shares: names, splits and directions on a sphere."""

from __future__ import annotations

import numpy as np

from lar_cli.data.viewgrid import GridSpec

CATEGORY_NAMES = (
    "alley",
    "beach",
    "cave",
    "desert",
    "forest",
    "garage",
    "harbor",
    "hotel_room",
    "kitchen",
    "library",
    "meadow",
    "museum",
    "office",
    "park",
    "plaza",
    "restaurant",
    "river",
    "ruins",
    "shop",
    "stadium",
    "station",
    "street",
    "subway",
    "temple",
    "theater",
    "workshop",
)


def category_names(n: int) -> list[str]:
    """Readable names for ``n`` synthetic categories (numbered past the 26 we have)."""
    return [CATEGORY_NAMES[i] if i < len(CATEGORY_NAMES) else f"category_{i:03d}" for i in range(n)]


def balanced_labels(n_classes: int, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """``per_class`` instances of every class, shuffled."""
    return rng.permutation(np.repeat(np.arange(n_classes), per_class))


def split_sizes(n: int, test: float = 0.2, val: float = 0.1) -> dict[str, int]:
    """Instance counts per split: ``test`` of all for test, ``val`` of all for validation."""
    n_test = int(round(n * test))
    n_val = int(round(n * val))
    return {"train": n - n_test - n_val, "val": n_val, "test": n_test}


def unit_vectors(lon_deg: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
    """Direction vectors (..., 3): x right, y up, z forward (lon 0, lat 0)."""
    lon, lat = np.radians(lon_deg), np.radians(lat_deg)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def view_directions(grid: GridSpec) -> np.ndarray:
    """(n_elev, n_azim, 3) viewing directions; elevations past +-90 deg continue over the pole."""
    elev, azim = np.meshgrid(grid.elevations_deg, grid.azimuths_deg, indexing="ij")
    return unit_vectors(azim, elev)


def angles_deg(views: np.ndarray, objects: np.ndarray) -> np.ndarray:
    """(N, V, k) angle in degrees between each of V view directions (V, 3) and each object (N, k, 3)."""
    cos_angle = np.einsum("vd,nkd->nvk", views, objects)
    return np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0)))


def visibility(views: np.ndarray, lon_deg: np.ndarray, lat_deg: np.ndarray, width_deg: float) -> np.ndarray:
    """(N, V, k) how much of each object (N, k) each view (V, 3) sees: a Gaussian of the angle
    between them, ``width_deg`` wide."""
    return np.exp(-0.5 * (angles_deg(views, unit_vectors(lon_deg, lat_deg)) / width_deg) ** 2)


def add_backgrounds(feats: np.ndarray, views: np.ndarray, backgrounds: np.ndarray, rng: np.random.Generator) -> None:
    """Add sky, wall and floor (``backgrounds``, (3, F)) to ``feats`` (N, V, F) in place, each
    by how much of it view (V, 3) looks at and by a per-scene strength."""
    up = views[:, 1]  # sine of the view's true latitude
    weights = np.stack([np.clip(up, 0, None), 1 - np.abs(up), np.clip(-up, 0, None)], axis=1)
    style = 1.0 + 0.3 * rng.normal(size=(len(feats), 1, 3))  # per-scene sky/wall/floor strength
    feats += np.einsum("vb,nb,bf->nvf", weights, style[:, 0], backgrounds)
