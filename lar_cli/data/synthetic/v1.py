"""Benchmark version 1: categories as sets of object kinds around the horizon.

* every category is defined by a *signature* of a few object kinds drawn from a shared pool, so
  one object (one view) is shared by several categories and is ambiguous, while two or three
  objects identify the category;
* the objects sit near the horizon, spread around the scene at an unknown rotation, so sky and
  floor views say nothing and an agent must learn to look level and turn to find the next cue;
* a random walk wastes views on sky and floor, so random looking is clearly worse.

Kept so that tables made with it can be rerun (``--version 1``). Version 2 (:mod:`.v2`) replaces
it because here a fixed sweep along the horizon finds every object without reading any view,
and the panoramas' per-category wall colour names the category in almost every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lar_cli.core.errors import LarError
from lar_cli.data.synthetic.common import add_backgrounds, balanced_labels, view_directions, visibility
from lar_cli.data.viewgrid import GridSpec

OBJECTS_PER_SCENE = 3


def class_signatures(n_classes: int, n_kinds: int, rng: np.random.Generator) -> np.ndarray:
    """(C, k) distinct sets of object kinds, each kind used about equally often.

    Kinds are dealt round-robin over a random order so that every kind is shared by several
    categories (one view never settles the question), and sets are redrawn until unique.
    """
    k = OBJECTS_PER_SCENE
    if n_kinds < k + 1:
        raise LarError(f"need at least {k + 1} object kinds, got {n_kinds}")
    signatures: list[tuple[int, ...]] = []
    usage = np.zeros(n_kinds)
    while len(signatures) < n_classes:
        order = np.argsort(usage + rng.random(n_kinds))  # least-used kinds first, ties random
        candidate = tuple(sorted(int(x) for x in order[:k]))
        if candidate in signatures:
            candidate = tuple(sorted(int(x) for x in rng.choice(n_kinds, size=k, replace=False)))
            if candidate in signatures:
                continue
        signatures.append(candidate)
        usage[list(candidate)] += 1
    return np.asarray(signatures, dtype=np.int64)


@dataclass
class SceneLayout:
    """Where each instance's objects are: kinds, longitudes and latitudes in degrees."""

    labels: np.ndarray  # (N,)
    kinds: np.ndarray  # (N, k) object kind of each object
    lon_deg: np.ndarray  # (N, k) azimuth of each object (0 = panorama centre, + = right)
    lat_deg: np.ndarray  # (N, k) elevation of each object (near the horizon)


def scene_layouts(labels: np.ndarray, signatures: np.ndarray, rng: np.random.Generator) -> SceneLayout:
    """Place each category's signature objects around the horizon at a random rotation."""
    n, k = len(labels), signatures.shape[1]
    rotation = rng.uniform(0, 360, size=(n, 1))
    spacing = np.arange(k)[None, :] * (360.0 / k)
    order = np.argsort(rng.random((n, k)), axis=1)  # objects in a random order around the scene
    kinds = np.take_along_axis(signatures[labels], order, axis=1)
    lon = (rotation + spacing + rng.normal(0, 12, size=(n, k)) + 180) % 360 - 180
    lat = rng.normal(0, 6, size=(n, k))
    return SceneLayout(labels=labels, kinds=kinds, lon_deg=lon, lat_deg=lat)


def object_kinds(n_classes: int) -> int:
    """How many object kinds the pool needs so that pairs of kinds outnumber the categories
    (two views can tell categories apart) while each kind is still shared by several."""
    return max(OBJECTS_PER_SCENE + 1, int(np.ceil(np.sqrt(2 * OBJECTS_PER_SCENE * n_classes))) + 2)


@dataclass
class FeatureScenes:
    """How scene layouts become feature vectors: one random look per object kind, per
    background band (sky, wall, floor) and per category (the faint wall tint), plus noise."""

    signatures: np.ndarray  # (C, k) object kinds of every category
    prototypes: np.ndarray  # (n_kinds, F) what each object kind looks like
    backgrounds: np.ndarray  # (3, F) sky, wall, floor
    gists: np.ndarray  # (C, F) each category's wall tint
    directions: np.ndarray  # (n_elev, n_azim, 3) where every view of the grid looks
    noise: float

    @classmethod
    def draw(cls, classes: int, dim: int, grid: GridSpec, noise: float, rng: np.random.Generator) -> FeatureScenes:
        """Random looks for ``classes`` categories of ``dim``-d features on ``grid``."""
        n_kinds = object_kinds(classes)
        signatures = class_signatures(classes, n_kinds, rng)
        prototypes = rng.normal(size=(n_kinds, dim)) / np.sqrt(dim) * 4.0
        backgrounds = rng.normal(size=(3, dim)) / np.sqrt(dim) * 4.0
        gists = rng.normal(size=(classes, dim)) / np.sqrt(dim) * 0.45
        return cls(signatures, prototypes, backgrounds, gists, view_directions(grid), noise)

    def features(self, layout: SceneLayout, rng: np.random.Generator) -> np.ndarray:
        """Features of every view of every scene: visible objects + sky/wall/floor + noise.

        The wall near the horizon carries a faint category-specific tint (``gists``), the way a
        scene's overall look hints at its category without settling it.
        """
        n = len(layout.labels)
        n_elev, n_azim, _ = self.directions.shape
        views = self.directions.reshape(-1, 3)  # (V, 3)
        seen = visibility(views, layout.lon_deg, layout.lat_deg, 20.0)  # (N, V, k)
        feats = np.einsum("nvk,nkf->nvf", seen, self.prototypes[layout.kinds])
        add_backgrounds(feats, views, self.backgrounds, rng)
        feats += np.einsum("v,nf->nvf", 1 - np.abs(views[:, 1]), self.gists[layout.labels])
        feats += self.noise * rng.normal(size=feats.shape)
        return feats.reshape(n, n_elev, n_azim, -1).astype(np.float16)


class FeatureBenchmark:
    """Version 1's features-only instances, generated in order from one random stream."""

    version = 1

    def __init__(self, instances: int, classes: int, dim: int, grid: GridSpec, noise: float, seed: int):
        self.rng = np.random.default_rng(seed)
        self.scenes = FeatureScenes.draw(classes, dim, grid, noise, self.rng)
        self.labels = balanced_labels(classes, int(np.ceil(instances / classes)), self.rng)[:instances]
        self.extra = {"signatures": self.scenes.signatures.tolist()}

    def features(self, lo: int, hi: int) -> np.ndarray:
        """Instances ``lo:hi``; each call continues the stream, so calls must run in order."""
        layout = scene_layouts(self.labels[lo:hi], self.scenes.signatures, self.rng)
        return self.scenes.features(layout, self.rng)
