"""Benchmark version 2: scenes where what is seen tells where to look next.

As in real scenes (a bed tells you the wardrobe is likely to one side):

* a category is a combination of three object kinds at category-specific *relative* offsets,
  placed at a random absolute pose (any azimuth, latitudes within +-60 deg), among distractor
  objects that every category shares; nothing else tells categories apart (sky, wall and floor
  look alike in all of them), so no view away from the objects carries a cue;
* every object kind points to one direction: its partner (the next object of the category)
  always lies that way from it, 60-90 deg off, one move of the paper's 5 x 7 motion set away.
  Part of a kind's look is the look of its direction (in the panoramas its shape, while its
  colour is its own), so an object seen tells where the next one is;
* one object is shared by several categories and settles nothing; two narrow it down to one
  or two categories; the three together identify it. The three pointers of a category close
  a triangle (the third object points back to the first), so a policy that follows them finds
  the whole category in three views wherever it first met one of its objects, while a fixed
  sweep meets objects only by chance.

Six directions, each pair of opposite ones in one of two mirror-image triangles; a category
takes one kind of each direction of one triangle, in one of the two orders around it, so four
triangle shapes occur. Kinds are dealt so that every kind is used about equally often and two
categories share as few pairs of kinds as the pool allows.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from lar_cli.core.errors import LarError
from lar_cli.data.synthetic.common import add_backgrounds, balanced_labels, view_directions, visibility
from lar_cli.data.viewgrid import GridSpec

# (d_lat, d_lon) in degrees from an object to its partner, one per direction. Directions
# 0, 1, 2 sum to zero (a closed triangle), and so do their opposites 3, 4, 5.
DIRECTIONS_DEG = np.array([(0, 90), (60, -30), (-60, -60), (0, -90), (-60, 30), (60, 60)], dtype=np.float64)
TRIANGLES = ((0, 1, 2), (3, 4, 5))
CLASS_OBJECTS = 3
DISTRACTOR_KINDS = 3  # kinds that appear in every category and point nowhere
DISTRACTORS_PER_SCENE = 2
BAND_DEG = 60.0  # every object's latitude lies within +-BAND_DEG
JITTER_DEG = 5.0  # per-object deviation from the category's offsets
VISIBILITY_DEG = 20.0  # width of the Gaussian by which a view sees an object (features-only)
CANDIDATES_PER_CLASS = 1.5  # kind combinations available per category, at least


@dataclass(frozen=True)
class CueDesign:
    """Which kinds make up each category, and which way each kind points.

    Kind ``d * per_direction + s`` is the ``s``-th kind pointing along direction ``d``; kinds from
    ``class_kinds`` on are distractors.
    """

    per_direction: int  # kinds pointing along each direction
    classes: np.ndarray  # (C, 3) kinds in triangle order: object i points to object i + 1 (mod 3)

    @property
    def class_kinds(self) -> int:
        return len(DIRECTIONS_DEG) * self.per_direction

    @property
    def n_kinds(self) -> int:
        return self.class_kinds + DISTRACTOR_KINDS

    def direction_of(self, kinds: np.ndarray) -> np.ndarray:
        """The direction index of each kind, -1 for a distractor."""
        kinds = np.asarray(kinds)
        return np.where(kinds < self.class_kinds, kinds // self.per_direction, -1)

    @classmethod
    def draw(cls, n_classes: int, rng: np.random.Generator) -> CueDesign:
        """``n_classes`` categories with distinct kind sets, dealt evenly from the smallest pool
        that offers :data:`CANDIDATES_PER_CLASS` combinations per category."""
        if n_classes < 2:
            raise LarError(f"need at least 2 classes, got {n_classes}")
        per_direction = 1
        while len(TRIANGLES) * per_direction**3 < CANDIDATES_PER_CLASS * n_classes:
            per_direction += 1
        return cls(
            per_direction,
            _deal_classes(_candidate_classes(per_direction, rng), n_classes, len(DIRECTIONS_DEG) * per_direction, rng),
        )

    def pointers_deg(self) -> np.ndarray:
        """(C, 3, 2) the offset (d_lat, d_lon) from each category object to its partner."""
        return DIRECTIONS_DEG[self.direction_of(self.classes)]


def _candidate_classes(per_direction: int, rng: np.random.Generator) -> np.ndarray:
    """Every kind combination with one kind per direction of a triangle, each in one of the two
    orders around it (drawn at random: one set of kinds must not make two categories, since
    pooled views could not tell them apart)."""
    combos = np.stack(np.meshgrid(*[np.arange(per_direction)] * CLASS_OBJECTS, indexing="ij"), -1).reshape(-1, 3)
    candidates = []
    for triangle in TRIANGLES:
        kinds = np.asarray(triangle)[None, :] * per_direction + combos  # (per_direction^3, 3)
        flip = rng.random(len(kinds)) < 0.5
        kinds[flip] = kinds[flip][:, [0, 2, 1]]
        candidates.append(kinds)
    return np.concatenate(candidates)


def _deal_classes(candidates: np.ndarray, n_classes: int, n_kinds: int, rng: np.random.Generator) -> np.ndarray:
    """Pick categories one by one: fewest pairs of kinds already in a category first, then the
    least-used kinds, ties at random."""
    pairs = np.zeros((n_kinds, n_kinds))
    usage = np.zeros(n_kinds)
    free = np.ones(len(candidates), dtype=bool)
    a, b, c = candidates.T
    chosen = []
    for _ in range(n_classes):
        shared = pairs[a, b] + pairs[a, c] + pairs[b, c]
        cost = shared * 1e6 + usage[a] + usage[b] + usage[c] + rng.random(len(candidates)) * 0.5
        pick = int(np.argmin(np.where(free, cost, np.inf)))
        free[pick] = False
        chosen.append(candidates[pick])
        for i, j in ((0, 1), (0, 2), (1, 2)):
            x, y = candidates[pick, i], candidates[pick, j]
            pairs[x, y] += 1
            pairs[y, x] += 1
        usage[candidates[pick]] += 1
    return np.asarray(chosen, dtype=np.int64)


@dataclass
class CueLayout:
    """Where each instance's objects are; the first three are its category's, in triangle order."""

    labels: np.ndarray  # (N,)
    kinds: np.ndarray  # (N, k)
    lon_deg: np.ndarray  # (N, k) azimuth (0 = panorama centre, + = right)
    lat_deg: np.ndarray  # (N, k) elevation, within +-BAND_DEG
    partner: np.ndarray  # (N, k) the object each one points to; -1 for a distractor

    def __getitem__(self, index: Any) -> CueLayout:
        """The layouts of some instances (a slice or index array)."""
        return CueLayout(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def __len__(self) -> int:
        return len(self.labels)


def cue_layouts(design: CueDesign, labels: np.ndarray, rng: np.random.Generator) -> CueLayout:
    """Place each instance's category triangle at a random azimuth and at a latitude that keeps
    it within the band, plus distractors anywhere in the band (uniform over its area)."""
    n = len(labels)
    kinds = design.classes[labels]
    steps = design.pointers_deg()[labels]  # (N, 3, 2)
    offsets = np.concatenate([np.zeros((n, 1, 2)), np.cumsum(steps[:, :-1], axis=1)], axis=1)
    low, high = offsets[..., 0].min(1), offsets[..., 0].max(1)
    base_lat = rng.uniform(-BAND_DEG - low, BAND_DEG - high)
    lat = base_lat[:, None] + offsets[..., 0] + rng.normal(0, JITTER_DEG, size=(n, CLASS_OBJECTS))
    lon = rng.uniform(0, 360, size=(n, 1)) + offsets[..., 1] + rng.normal(0, JITTER_DEG, size=(n, CLASS_OBJECTS))
    d = DISTRACTORS_PER_SCENE
    sine = np.sin(np.radians(BAND_DEG))
    d_lat = np.degrees(np.arcsin(rng.uniform(-sine, sine, size=(n, d))))
    d_lon = rng.uniform(0, 360, size=(n, d))
    d_kinds = design.class_kinds + rng.integers(0, DISTRACTOR_KINDS, size=(n, d))
    partner = np.concatenate([np.tile([1, 2, 0], (n, 1)), np.full((n, d), -1)], axis=1)
    return CueLayout(
        labels=labels,
        kinds=np.concatenate([kinds, d_kinds], axis=1),
        lon_deg=(np.concatenate([lon, d_lon], axis=1) + 180) % 360 - 180,
        lat_deg=np.clip(np.concatenate([lat, d_lat], axis=1), -BAND_DEG, BAND_DEG),
        partner=partner,
    )


@dataclass
class CueLooks:
    """How layouts become feature vectors: each category kind looks like its own random vector
    plus its direction's (so what points the same way looks partly alike), each distractor
    like a random vector of the same length; sky, wall and floor alike in every category."""

    prototypes: np.ndarray  # (n_kinds, F)
    backgrounds: np.ndarray  # (3, F) sky, wall, floor
    directions: np.ndarray  # (n_elev, n_azim, 3) where every view of the grid looks
    noise: float

    @classmethod
    def draw(cls, design: CueDesign, dim: int, grid: GridSpec, noise: float, rng: np.random.Generator) -> CueLooks:
        scale = 4.0 / np.sqrt(dim)
        pointing = rng.normal(size=(len(DIRECTIONS_DEG), dim)) * scale
        own, unshared = rng.normal(size=(2, design.n_kinds, dim)) * scale
        direction = design.direction_of(np.arange(design.n_kinds))
        prototypes = own + np.where(direction[:, None] >= 0, pointing[direction], unshared)
        backgrounds = rng.normal(size=(3, dim)) * scale
        return cls(prototypes, backgrounds, view_directions(grid), noise)

    def features(self, layout: CueLayout, rng: np.random.Generator) -> np.ndarray:
        """Features of every view of every scene: visible objects + sky/wall/floor + noise."""
        n_elev, n_azim, _ = self.directions.shape
        views = self.directions.reshape(-1, 3)
        seen = visibility(views, layout.lon_deg, layout.lat_deg, VISIBILITY_DEG)  # (N, V, k)
        feats = np.einsum("nvk,nkf->nvf", seen, self.prototypes[layout.kinds])
        add_backgrounds(feats, views, self.backgrounds, rng)
        feats += self.noise * rng.normal(size=feats.shape)
        return feats.reshape(len(layout), n_elev, n_azim, -1).astype(np.float16)


def draw_scenes(instances: int, classes: int, seed: int) -> tuple[CueDesign, CueLayout]:
    """The design and every instance's layout (labels balanced, shuffled) for ``seed``; each
    from its own stream of the seed, so they are the same whatever else is drawn."""
    design = CueDesign.draw(classes, np.random.default_rng([seed, 0]))
    layout_rng = np.random.default_rng([seed, 1])
    labels = balanced_labels(classes, int(np.ceil(instances / classes)), layout_rng)[:instances]
    return design, cue_layouts(design, labels, layout_rng)


class FeatureBenchmark:
    """Version 2's features-only instances. Looks and noise have their own streams of the seed
    too, so the scenes of a file can be redrawn from its settings alone (for the oracle, for
    pictures) without its features."""

    version = 2

    def __init__(self, instances: int, classes: int, dim: int, grid: GridSpec, noise: float, seed: int):
        self.design, self.layout = draw_scenes(instances, classes, seed)
        self.labels = self.layout.labels
        self.looks = CueLooks.draw(self.design, dim, grid, noise, np.random.default_rng([seed, 2]))
        self.rng = np.random.default_rng([seed, 3])
        self.extra = {"classes_kinds": self.design.classes.tolist(), "kinds_per_direction": self.design.per_direction}

    def features(self, lo: int, hi: int) -> np.ndarray:
        """Instances ``lo:hi``; the noise stream continues, so calls must run in order."""
        return self.looks.features(self.layout[lo:hi], self.rng)
