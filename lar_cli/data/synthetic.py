"""The built-in synthetic benchmark: scenes where looking well beats looking at random.

Real SUN360 and GERMS cannot be shipped, so every command can run on this instead. The scenes
are built to make the paper's question real:

* every category is defined by a *signature* of a few object kinds drawn from a shared pool, so
  one object (one view) is shared by several categories and is ambiguous, while two or three
  objects identify the category;
* the objects sit near the horizon, spread around the scene at an unknown rotation, so sky and
  floor views say nothing and an agent must learn to look level and turn to find the next cue;
* a random walk wastes views on sky and floor, so random looking is clearly worse.

The same :class:`SceneLayout` is rendered two ways: as equirectangular JPEG panoramas (which
``lar prepare sun360`` turns into view grids, exercising the real pipeline) or directly as
feature vectors (``--features-only``, at any scale, for speed and memory benchmarks). A
GERMS-like turntable set (objects that show a distinctive facet only at some arm angles) is
written in the MATLAB layout that ``lar prepare germs`` reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np
import scipy.io

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.progress import progress
from lar_cli.core.provenance import atomic_path, provenance
from lar_cli.data.motions import block_motions
from lar_cli.data.projection import sun360_grid
from lar_cli.data.viewgrid import SPLITS, GridSpec, ViewGridMeta, create_viewgrid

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
N_SHAPES = 10  # object kinds the panorama renderer can draw (shape x colour)
OBJECTS_PER_SCENE = 3
OBJECT_HALF_SIZE_DEG = 17.0


def category_names(n: int) -> list[str]:
    """Readable names for ``n`` synthetic categories (numbered past the 26 we have)."""
    return [CATEGORY_NAMES[i] if i < len(CATEGORY_NAMES) else f"category_{i:03d}" for i in range(n)]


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


def balanced_labels(n_classes: int, per_class: int, rng: np.random.Generator) -> np.ndarray:
    """``per_class`` instances of every class, shuffled."""
    return rng.permutation(np.repeat(np.arange(n_classes), per_class))


# ------------------------------------------------------------------------- directions on a sphere


def unit_vectors(lon_deg: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
    """Direction vectors (..., 3): x right, y up, z forward (lon 0, lat 0)."""
    lon, lat = np.radians(lon_deg), np.radians(lat_deg)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def view_directions(grid: GridSpec) -> np.ndarray:
    """(n_elev, n_azim, 3) viewing directions; elevations past +-90 deg continue over the pole."""
    elev, azim = np.meshgrid(grid.elevations_deg, grid.azimuths_deg, indexing="ij")
    return unit_vectors(azim, elev)


# ------------------------------------------------------------------------------ features-only mode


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
        objects = unit_vectors(layout.lon_deg, layout.lat_deg)  # (N, k, 3)
        cos_angle = np.einsum("vd,nkd->nvk", views, objects)
        angle = np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0)))
        visibility = np.exp(-0.5 * (angle / 20.0) ** 2)  # (N, V, k)
        feats = np.einsum("nvk,nkf->nvf", visibility, self.prototypes[layout.kinds])
        up = views[:, 1]  # sine of the view's true latitude
        weights = np.stack([np.clip(up, 0, None), 1 - np.abs(up), np.clip(-up, 0, None)], axis=1)
        style = 1.0 + 0.3 * rng.normal(size=(n, 1, 3))  # per-scene sky/wall/floor strength
        feats += np.einsum("vb,nb,bf->nvf", weights, style[:, 0], self.backgrounds)
        feats += np.einsum("v,nf->nvf", weights[:, 1], self.gists[layout.labels])
        feats += self.noise * rng.normal(size=feats.shape)
        return feats.reshape(n, n_elev, n_azim, -1).astype(np.float16)


def split_sizes(n: int, test: float = 0.2, val: float = 0.1) -> dict[str, int]:
    """Instance counts per split: ``test`` of all for test, ``val`` of all for validation."""
    n_test = int(round(n * test))
    n_val = int(round(n * val))
    return {"train": n - n_test - n_val, "val": n_val, "test": n_test}


def write_synthetic_viewgrid(
    path: str | Path,
    instances: int = 8992,
    classes: int = 26,
    grid: tuple[int, int] = (12, 12),
    dim: int = 1024,
    seed: int = 0,
    noise: float = 0.35,
    chunk: int = 256,
    quiet: bool = False,
) -> Path:
    """Write a SUN360-like view grid directly as features, chunk by chunk (memory stays flat)."""
    if instances < 3 * classes:
        raise LarError(f"--instances {instances} is too few for {classes} classes (need 3 per class)")
    if dim < 8:
        raise LarError(f"--dim {dim} is too small (at least 8)")
    rng = np.random.default_rng(seed)
    spec = sun360_grid(*grid)
    scenes = FeatureScenes.draw(classes, dim, spec, noise, rng)
    labels = balanced_labels(classes, int(np.ceil(instances / classes)), rng)[:instances]
    sizes = split_sizes(instances)
    config = dict(
        mode="features-only", instances=instances, classes=classes, grid=list(grid), dim=dim, seed=seed, noise=noise
    )
    meta = ViewGridMeta(
        dataset="synthetic-sun360",
        grid=spec,
        classes=category_names(classes),
        feature_dim=dim,
        motions=block_motions(2, 3),
        default_T=5,
        proprio_axis="elevation",
        backbone="synthetic",
        provenance=provenance(config),
        extra={"signatures": scenes.signatures.tolist()},
    )
    path = Path(path)
    with atomic_path(path) as tmp:
        with create_viewgrid(tmp, meta, sizes) as handle:
            start = 0
            for split in SPLITS:
                _fill_split(handle[split], labels[start : start + sizes[split]], scenes, rng, chunk, quiet, start)
                start += sizes[split]
    return path


def _fill_split(
    group: h5py.Group,
    labels: np.ndarray,
    scenes: FeatureScenes,
    rng: np.random.Generator,
    chunk: int,
    quiet: bool,
    offset: int,
) -> None:
    """Generate and write one split's instances in chunks."""
    n = len(labels)
    group["labs"][...] = labels
    group["ids"][...] = np.asarray([f"synthetic/{offset + i:06d}" for i in range(n)], dtype=object)
    starts = range(0, n, chunk)
    for lo in progress(starts, total=len(starts), desc=f"synthetic {group.name}", quiet=quiet):
        hi = min(lo + chunk, n)
        layout = scene_layouts(labels[lo:hi], scenes.signatures, rng)
        group["feats"][lo:hi] = scenes.features(layout, rng)


# ------------------------------------------------------------------------------------ panoramas


def _palette() -> np.ndarray:
    """One distinct, saturated BGR colour per object kind."""
    hues = (np.arange(N_SHAPES) * 180 // N_SHAPES).astype(np.uint8)
    hsv = np.stack([hues, np.full(N_SHAPES, 220, np.uint8), np.full(N_SHAPES, 230, np.uint8)], 1)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(np.float32)


def _shape_mask(kind: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where object ``kind`` covers the tangent-plane coordinates (u, v) in [-1, 1]."""
    r, m = np.hypot(u, v), np.maximum(np.abs(u), np.abs(v))
    shapes = (
        lambda: r < 1.0,  # disc
        lambda: (r > 0.55) & (r < 1.0),  # ring
        lambda: m < 0.85,  # square
        lambda: np.abs(u) + np.abs(v) < 1.0,  # diamond
        lambda: (v > -0.8) & (v < 0.9) & (np.abs(u) < (0.9 - v) * 0.55),  # triangle
        lambda: ((np.abs(u) < 0.3) | (np.abs(v) < 0.3)) & (m < 1.0),  # cross
        lambda: (m < 0.9) & (np.floor((v + 1) * 3) % 2 == 0),  # horizontal stripes
        lambda: (m < 0.9) & ((np.floor((u + 1) * 2) + np.floor((v + 1) * 2)) % 2 == 0),  # checker
        lambda: (m < 0.9) & (np.floor((u + 1) * 3) % 2 == 0),  # vertical bars
        lambda: (r < 1.0) & (np.abs(v) > 0.25),  # split disc
    )
    return shapes[kind % N_SHAPES]()


def render_panorama(
    kinds: np.ndarray,
    lon_deg: np.ndarray,
    lat_deg: np.ndarray,
    wall_bgr: np.ndarray,
    size: tuple[int, int],
    rng: np.random.Generator,
) -> np.ndarray:
    """An equirectangular BGR panorama (H, W, 3) uint8 of one scene layout.

    ``wall_bgr`` is the category's wall colour (jittered per scene): a hint, not an answer.
    """
    width, height = size
    lon = ((np.arange(width) + 0.5) / width * 360.0) - 180.0
    lat = 90.0 - (np.arange(height) + 0.5) / height * 180.0
    dirs = unit_vectors(*np.meshgrid(lon, lat))  # (H, W, 3)
    up = dirs[..., 1:2]
    sky = rng.uniform(120, 250, size=3)
    wall = np.clip(wall_bgr + rng.normal(0, 30, size=3), 0, 255)
    floor = rng.uniform(40, 160, size=3)
    image = np.where(up > 0, sky * up + wall * (1 - up), floor * (-up) + wall * (1 + up))
    image = image + rng.normal(0, 10, size=(height, width, 1)) * (up < 0)  # textured floor
    palette = _palette()
    half = np.tan(np.radians(OBJECT_HALF_SIZE_DEG))
    for kind, lo, la in zip(kinds, lon_deg, lat_deg):
        centre = unit_vectors(np.asarray(lo), np.asarray(la))
        e_u = np.array([np.cos(np.radians(lo)), 0.0, -np.sin(np.radians(lo))])
        e_v = np.cross(centre, e_u)
        depth = dirs @ centre
        ahead = depth > 0.2
        u = np.where(ahead, (dirs @ e_u) / np.maximum(depth, 1e-6), 9.0) / half
        v = np.where(ahead, (dirs @ e_v) / np.maximum(depth, 1e-6), 9.0) / half
        mask = _shape_mask(int(kind), u, -v if e_v[1] < 0 else v)
        image[mask] = palette[int(kind) % N_SHAPES]
    image = image + rng.normal(0, 4, size=image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def _jpeg_bytes(image: np.ndarray, target: Path) -> bytes:
    """``image`` encoded as JPEG; OpenCV reports a failed encode only by a flag, and writing its
    buffer regardless would leave a file that no reader can open."""
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        raise file_error(target, "OpenCV could not encode the panorama as JPEG")
    return data.tobytes()


def write_synthetic_panoramas(
    out_dir: str | Path,
    categories: int = 10,
    per_category: int = 30,
    pano_size: tuple[int, int] = (512, 256),
    seed: int = 0,
    quiet: bool = False,
) -> Path:
    """Write ``OUT/panoramas/<category>/<n>.jpg`` in SUN360's layout, plus a README of the recipe."""
    if categories < 2 or per_category < 1:
        raise LarError("need at least 2 categories and 1 panorama per category")
    width, height = pano_size
    if width != 2 * height:
        raise LarError(f"--pano-size {width}x{height}: equirectangular panoramas are 2:1 (e.g. 512x256)")
    rng = np.random.default_rng(seed)
    signatures = class_signatures(categories, min(N_SHAPES, object_kinds(categories)), rng)
    labels = np.repeat(np.arange(categories), per_category)
    layout = scene_layouts(labels, signatures, rng)
    walls = rng.uniform(60, 200, size=(categories, 3))
    names = category_names(categories)
    root = Path(out_dir) / "panoramas"
    for i in progress(range(len(labels)), total=len(labels), desc="panoramas", quiet=quiet):
        folder = root / names[labels[i]]
        folder.mkdir(parents=True, exist_ok=True)
        image = render_panorama(layout.kinds[i], layout.lon_deg[i], layout.lat_deg[i], walls[labels[i]], pano_size, rng)
        target = folder / f"{names[labels[i]]}_{i % per_category:04d}.jpg"
        with atomic_path(target) as tmp:
            tmp.write_bytes(_jpeg_bytes(image, target))
    recipe = dict(
        categories=categories,
        per_category=per_category,
        pano_size=list(pano_size),
        seed=seed,
        signatures=signatures.tolist(),
        **provenance({"seed": seed}),
    )
    (root / "recipe.json").write_text(json.dumps(recipe, indent=2) + "\n", encoding="utf-8")
    return root


# ------------------------------------------------------------------------------------- turntable


def synthetic_turntable(
    objects: int = 24, videos: int = 6, dim: int = 128, seed: int = 0, noise: float = 0.6
) -> dict[str, dict[str, np.ndarray]]:
    """GERMS-like frames per split: features, joint angle (deg), 1-based label, track id.

    Objects come in families that share their overall look; each object shows a distinctive
    facet only around one arm angle, and each video sweeps part of the arm's range, so some
    angles are never seen in a video. Half of each object's videos are for training.
    """
    rng = np.random.default_rng(seed)
    family = np.arange(objects) // 3
    family_look = rng.normal(size=(family.max() + 1, dim)) / np.sqrt(dim) * 3.0
    facet = rng.normal(size=(objects, dim)) / np.sqrt(dim) * 3.0
    facet_angle = rng.uniform(-150, 150, size=objects)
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
            rec = splits[split]
            rec["data"].append(frames.astype(np.float32))
            rec["joints"].append(angles[:, None])
            rec["labels"].append(np.full((n_frames, 1), obj + 1, dtype=np.int32))
            rec["track"].append(np.full((n_frames, 1), track, dtype=np.int32))
            track += 1
    return {s: {k: np.concatenate(v) for k, v in rec.items()} for s, rec in splits.items()}


def write_synthetic_germs(out_dir: str | Path, objects: int = 24, dim: int = 128, seed: int = 0) -> Path:
    """Write ``OUT/germs/{train,test}.mat`` (MATLAB v5) in the layout ``lar prepare germs`` reads."""
    root = Path(out_dir) / "germs"
    root.mkdir(parents=True, exist_ok=True)
    names = np.array([f"toy_{i:03d}" for i in range(objects)], dtype=object)
    for split, arrays in synthetic_turntable(objects=objects, dim=dim, seed=seed).items():
        with atomic_path(root / f"{split}.mat") as tmp:
            scipy.io.savemat(tmp, {**arrays, "names": names}, format="5", do_compression=False)
    return root
