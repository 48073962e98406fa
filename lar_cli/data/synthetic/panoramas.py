"""The built-in benchmark as equirectangular JPEG panoramas, in SUN360's folder layout.

``lar prepare sun360`` turns them into view grids, so the built-in benchmark exercises the real
pipeline. Objects are flat shapes drawn on the sphere; which shape and which colour says what
the object is (in version 2 the colour is the direction its partner lies in).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lar_cli.core.errors import LarError, file_error
from lar_cli.core.progress import progress
from lar_cli.core.provenance import atomic_path, provenance, write_json_atomic
from lar_cli.data.synthetic import v1, v2
from lar_cli.data.synthetic.common import category_names, unit_vectors
from lar_cli.data.synthetic.features_only import LATEST, check_version

N_SHAPES = 10  # shapes the renderer can draw
OBJECT_HALF_SIZE_DEG = 17.0
DISTRACTOR_BGR = np.array([[240, 240, 240], [25, 25, 25], [240, 240, 240]], dtype=np.float32)  # v2
COLOUR_LEVELS = (32, 96, 160, 224)  # the centres of the colour histogram's 4 levels per channel


def _palette(n: int) -> np.ndarray:
    """``n`` distinct, saturated BGR colours, evenly spaced in hue (version 1)."""
    hues = (np.arange(n) * 180 // n).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 220, np.uint8), np.full(n, 230, np.uint8)], 1)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(np.float32)


def kind_colours(n: int) -> np.ndarray:
    """(n, 3) BGR colours for version 2's kinds, one each: centres of distinct bins of the
    features' 4 x 4 x 4 colour histogram, at least two levels apart from grey (walls are grey),
    the most saturated first."""
    levels = np.asarray(COLOUR_LEVELS, dtype=np.float32)
    grid = np.stack(np.meshgrid(*[np.arange(len(levels))] * 3, indexing="ij"), -1).reshape(-1, 3)
    spread = grid.max(1) - grid.min(1)
    usable = grid[np.argsort(-spread, kind="stable")][: int((spread >= 2).sum())]
    if n > len(usable):
        raise LarError(
            f"version 2 panoramas have colours for {len(usable)} object kinds; this needs {n} (fewer categories)"
        )
    return levels[usable[:n]]


def _shape_mask(shape: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where ``shape`` covers the tangent-plane coordinates (u, v) in [-1, 1]."""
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
    return shapes[shape % N_SHAPES]()


@dataclass
class PanoramaScene:
    """What one panorama shows: its objects (shape, BGR colour, where) and its wall colour."""

    shapes: np.ndarray  # (k,)
    colours: np.ndarray  # (k, 3) BGR
    lon_deg: np.ndarray  # (k,)
    lat_deg: np.ndarray  # (k,)
    wall_bgr: np.ndarray  # (3,), jittered again per panorama by the renderer


# No shape reaches past |u|, |v| <= 1 (tangent-plane units of the half size): a covered pixel is
# within atan(sqrt(2) tan(half size)) of the object's centre, 23.4 deg at 17 deg. Only pixels
# that close are shaded, so drawing an object costs one dot product over the image.
COVERED_MIN_DEPTH = float(np.cos(np.arctan(np.sqrt(2.0) * np.tan(np.radians(OBJECT_HALF_SIZE_DEG)))))


@functools.lru_cache(maxsize=4)
def _pixel_directions(width: int, height: int) -> np.ndarray:
    """The unit direction (H, W, 3) of every pixel's centre of an equirectangular image (read-only)."""
    lon = ((np.arange(width) + 0.5) / width * 360.0) - 180.0
    lat = 90.0 - (np.arange(height) + 0.5) / height * 180.0
    dirs = unit_vectors(*np.meshgrid(lon, lat))
    dirs.flags.writeable = False
    return dirs


def render_panorama(scene: PanoramaScene, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """An equirectangular BGR panorama (H, W, 3) uint8 of one scene."""
    width, height = size
    dirs = _pixel_directions(width, height)
    up = dirs[:, :1, 1:2]  # (H, 1, 1): how far up a row looks, the same along the row
    sky = rng.uniform(120, 250, size=3)
    wall = np.clip(scene.wall_bgr + rng.normal(0, 30, size=3), 0, 255)
    floor = rng.uniform(40, 160, size=3)
    rows = np.where(up > 0, sky * up + wall * (1 - up), floor * (-up) + wall * (1 + up))  # (H, 1, 3)
    image = rows + rng.normal(0, 10, size=(height, width, 1)) * (up < 0)  # textured floor
    half = np.tan(np.radians(OBJECT_HALF_SIZE_DEG))
    for shape, colour, lo, la in zip(scene.shapes, scene.colours, scene.lon_deg, scene.lat_deg):
        centre = unit_vectors(np.asarray(lo), np.asarray(la))
        e_u = np.array([np.cos(np.radians(lo)), 0.0, -np.sin(np.radians(lo))])
        e_v = np.cross(centre, e_u)
        depth = dirs @ centre
        rows, cols = np.nonzero(depth > COVERED_MIN_DEPTH)  # the pixels the object may cover
        near, near_depth = dirs[rows, cols], depth[rows, cols]
        u = (near @ e_u) / near_depth / half
        v = (near @ e_v) / near_depth / half
        covered = _shape_mask(int(shape), u, -v if e_v[1] < 0 else v)
        image[rows[covered], cols[covered]] = colour
    image = image + rng.normal(0, 4, size=image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


class Version1Panoramas:
    """Version 1: a category's signature kinds around the horizon (each kind its own shape and
    colour), on the category's own wall colour."""

    def __init__(self, categories: int, per_category: int, seed: int):
        self.rng = np.random.default_rng(seed)
        signatures = v1.class_signatures(categories, min(N_SHAPES, v1.object_kinds(categories)), self.rng)
        self.labels = np.repeat(np.arange(categories), per_category)
        self.layout = v1.scene_layouts(self.labels, signatures, self.rng)
        self.walls = self.rng.uniform(60, 200, size=(categories, 3))
        self.signatures = signatures

    def scene(self, i: int) -> PanoramaScene:
        kinds = self.layout.kinds[i]
        colours = _palette(N_SHAPES)[kinds % N_SHAPES]
        return PanoramaScene(kinds, colours, self.layout.lon_deg[i], self.layout.lat_deg[i], self.walls[self.labels[i]])

    def recipe(self, files: list[str]) -> dict[str, Any]:
        """What the recipe records of the scenes: the categories' signatures."""
        return {"signatures": self.signatures.tolist()}


class Version2Panoramas:
    """Version 2 (:mod:`.v2`): colour = which kind (each its own), shape = its direction (the
    look that points to its partner); distractors white or black in shapes of their own; every
    wall a random grey, whatever the category."""

    def __init__(self, categories: int, per_category: int, seed: int):
        self.design = v2.CueDesign.draw(categories, np.random.default_rng([seed, 0]))
        self.colours = np.concatenate([kind_colours(self.design.class_kinds), DISTRACTOR_BGR])
        self.labels = np.repeat(np.arange(categories), per_category)
        self.layout = v2.cue_layouts(self.design, self.labels, np.random.default_rng([seed, 1]))
        self.rng = np.random.default_rng([seed, 2])

    def scene(self, i: int) -> PanoramaScene:
        kinds = self.layout.kinds[i]
        direction = self.design.direction_of(kinds)
        shapes = np.where(direction >= 0, direction, len(v2.DIRECTIONS_DEG) + kinds - self.design.class_kinds)
        wall = self.rng.uniform(80, 180) + self.rng.normal(0, 12, size=3)
        return PanoramaScene(shapes, self.colours[kinds], self.layout.lon_deg[i], self.layout.lat_deg[i], wall)

    def recipe(self, files: list[str]) -> dict[str, Any]:
        """What the recipe records of the scenes: the design, and the layout of every panorama
        (by its path under ``panoramas/``), for the oracle and for pictures."""
        layouts = {
            name: {
                "kinds": self.layout.kinds[i].tolist(),
                "lon_deg": np.round(self.layout.lon_deg[i], 2).tolist(),
                "lat_deg": np.round(self.layout.lat_deg[i], 2).tolist(),
                "partner": self.layout.partner[i].tolist(),
            }
            for i, name in enumerate(files)
        }
        return {
            "classes_kinds": self.design.classes.tolist(),
            "kinds_per_direction": self.design.per_direction,
            "layouts": layouts,
        }


PANORAMAS = {1: Version1Panoramas, 2: Version2Panoramas}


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
    version: int = LATEST,
) -> Path:
    """Write ``OUT/panoramas/<category>/<n>.jpg`` in SUN360's layout, plus ``recipe.json`` (the
    settings, the version, the design and, from version 2, every panorama's layout), last."""
    check_version(version)
    if categories < 2 or per_category < 1:
        raise LarError("need at least 2 categories and 1 panorama per category")
    width, height = pano_size
    if width != 2 * height:
        raise LarError(f"--pano-size {width}x{height}: equirectangular panoramas are 2:1 (e.g. 512x256)")
    scenes = PANORAMAS[version](categories, per_category, seed)
    names = category_names(categories)
    root = Path(out_dir) / "panoramas"
    files = []
    for i in progress(range(len(scenes.labels)), total=len(scenes.labels), desc="panoramas", quiet=quiet):
        folder = root / names[scenes.labels[i]]
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{names[scenes.labels[i]]}_{i % per_category:04d}.jpg"
        image = render_panorama(scenes.scene(i), pano_size, scenes.rng)
        with atomic_path(target) as tmp:
            tmp.write_bytes(_jpeg_bytes(image, target))
        files.append(target.relative_to(root).as_posix())
    recipe = dict(
        categories=categories,
        per_category=per_category,
        pano_size=list(pano_size),
        seed=seed,
        version=version,
        **scenes.recipe(files),
        **provenance({"seed": seed, "version": version}),
    )
    write_json_atomic(root / "recipe.json", recipe)
    return root


def recipe_scenes(pano_root: str | Path) -> dict[str, Any] | None:
    """The scene layouts a panorama folder's ``recipe.json`` records, as ``prepare_sun360``'s
    ``scenes`` (``{"layouts": {path: layout}}``); None for a folder of real panoramas or of
    version 1, whose recipe has none. A recipe that cannot be read is one line naming it."""
    path = Path(pano_root) / "recipe.json"
    if not path.is_file():
        return None
    try:
        recipe = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise file_error(path, f"cannot be read as the built-in benchmark's recipe ({exc})") from None
    layouts = recipe.get("layouts") if isinstance(recipe, dict) else None
    return {"layouts": layouts} if isinstance(layouts, dict) and layouts else None
