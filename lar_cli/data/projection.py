"""Equirectangular panorama -> perspective views on a pose grid (conventions: docs/sun360.md).

All views of a grid are rendered by ONE ``cv2.remap`` call on a padded panorama. The sampling
maps depend only on (panorama size, grid, field of view, view size), so they are computed once
and reused for every panorama of that size: per panorama the cost is one padding copy and one
fixed-point bilinear remap, which is what makes preparing 8992 panoramas x 144 views cheap.

Conventions (the same as the SUN360 view grids of the paper, made explicit):

- longitude 0 is the panorama's centre column, positive longitude is to the right in the image;
  latitude +90 is the top row. Pixel (row r, column c) has its centre at
  lon = ((c + 0.5) / W - 0.5) * 360, lat = (0.5 - (r + 0.5) / H) * 180.
- a pose (elevation e, azimuth a) is a pinhole camera turned right by a (yaw) and pitched up
  by e. Pitch keeps going past +-90 deg: e = 120 looks over the zenith at the scene behind,
  upside down, which is how a 12 x 30 deg = 360 deg elevation axis wraps around the sphere.
  A clamped grid (``sun360_grid(..., "clamp")``) keeps every elevation strictly inside +-90.
- ``fov_deg`` is the horizontal field of view, spanned between the OUTER EDGES of the first
  and last pixel columns; the vertical one follows from the aspect ratio (equal for square
  views).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from lar_cli.data.viewgrid import GridSpec

SUN360_ELEVATIONS_DEG = tuple(float(-150 + 30 * i) for i in range(12))  # index 5 is the horizon
SUN360_AZIMUTHS_DEG = tuple(float(30 * j) for j in range(12))


ELEVATION_MODES = ("wrap", "clamp")


def sun360_grid(n_elev: int = 12, n_azim: int = 12, elevations: str = "wrap") -> GridSpec:
    """The pose grid of ``lar prepare sun360``: azimuths evenly cover 360 deg and wrap; the
    elevations as ``elevations`` says.

    ``wrap`` (the paper's grid generalised): elevations evenly cover 360 deg, continuing over
    the poles, and wrap. They are ``(i - n_elev // 2 + 1) * step`` so that for 12 x 30 deg
    index 5 is the horizon and the list runs -150..180, the layout used throughout
    docs/sun360.md.

    ``clamp`` (the look-around papers' grid): elevations evenly spaced strictly inside
    (-90, 90), ``-90 + (i + 0.5) * 180 / n_elev`` (4 -> -67.5, -22.5, 22.5, 67.5); the axis
    does not wrap, so the camera stops at the top and bottom rows.
    """
    if elevations not in ELEVATION_MODES:
        raise ValueError(f"elevations must be one of {ELEVATION_MODES}, got {elevations!r}")
    a_step = 360.0 / n_azim
    azims = tuple(float(j * a_step) for j in range(n_azim))
    if elevations == "clamp":
        e_step = 180.0 / n_elev
        elevs = tuple(float(-90.0 + (i + 0.5) * e_step) for i in range(n_elev))
        return GridSpec(elevs, azims, wrap_elev=False, wrap_azim=True)
    e_step = 360.0 / n_elev
    elevs = tuple(float((i - n_elev // 2 + 1) * e_step) for i in range(n_elev))
    return GridSpec(elevs, azims, wrap_elev=True, wrap_azim=True)


def pose_rotation(elev_deg: float, azim_deg: float) -> np.ndarray:
    """Camera-to-world rotation: pitch up by ``elev_deg`` then turn right by ``azim_deg``.

    World axes: x right of the panorama centre, y up, z towards the centre column.
    """
    e, a = np.deg2rad(elev_deg), np.deg2rad(azim_deg)
    pitch = np.array([[1, 0, 0], [0, np.cos(e), np.sin(e)], [0, -np.sin(e), np.cos(e)]])
    yaw = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return yaw @ pitch


def camera_rays(fov_deg: float, view_hw: tuple[int, int]) -> np.ndarray:
    """Unnormalised rays (h, w, 3) through the pixel centres of a pinhole view (x right, y up)."""
    h, w = view_hw
    focal = (w / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    xs = (np.arange(w) + 0.5 - w / 2) / focal
    ys = -(np.arange(h) + 0.5 - h / 2) / focal
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy, np.ones_like(gx)], axis=-1)


def rays_to_pixels(rays: np.ndarray, pano_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Equirectangular (column, row) coordinates of world rays, before padding."""
    h, w = pano_hw
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    lon = np.arctan2(x, z)
    lat = np.arctan2(y, np.hypot(x, z))
    cols = (lon / (2 * np.pi) + 0.5) * w - 0.5
    rows = (0.5 - lat / np.pi) * h - 0.5
    return cols, rows


def pad_panorama(pano: np.ndarray) -> np.ndarray:
    """Add one pixel on every side so bilinear sampling never leaves the image.

    Columns wrap around (longitude is periodic); the row beyond a pole is the pole row itself
    half a turn away, which is the pixel that is really adjacent across the pole.
    """
    h, w = pano.shape[:2]
    padded = np.empty((h + 2, w + 2) + pano.shape[2:], dtype=pano.dtype)
    padded[1:-1, 1:-1] = pano
    padded[0, 1:-1] = np.roll(pano[0], w // 2, axis=0)
    padded[-1, 1:-1] = np.roll(pano[-1], w // 2, axis=0)
    padded[:, 0] = padded[:, -2]
    padded[:, -1] = padded[:, 1]
    return padded


@dataclass(frozen=True)
class ViewProjector:
    """Renders every view of a grid from panoramas of one size, with maps built once."""

    grid: GridSpec
    fov_deg: float
    view_hw: tuple[int, int]
    pano_hw: tuple[int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "_maps", self._build_maps())

    def _build_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Fixed-point remap maps for all views stacked vertically: (n_views * h, w)."""
        rays = camera_rays(self.fov_deg, self.view_hw).reshape(-1, 3)
        cols, rows = [], []
        for elev in self.grid.elevations_deg:
            for azim in self.grid.azimuths_deg:
                c, r = rays_to_pixels(rays @ pose_rotation(elev, azim).T, self.pano_hw)
                cols.append(c)
                rows.append(r)
        h, w = self.view_hw
        map_x = (np.concatenate(cols) + 1).astype(np.float32).reshape(-1, w)
        map_y = (np.concatenate(rows) + 1).astype(np.float32).reshape(-1, w)
        return cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)

    def project(self, pano: np.ndarray) -> np.ndarray:
        """All views of one panorama: (n_elev, n_azim, h, w, channels) of the input's dtype."""
        if pano.shape[:2] != self.pano_hw:
            raise ValueError(f"panorama is {pano.shape[:2]}, projector built for {self.pano_hw}")
        map_xy, map_frac = self._maps  # type: ignore[attr-defined]
        views = cv2.remap(pad_panorama(pano), map_xy, map_frac, cv2.INTER_LINEAR)
        n_elev, n_azim = self.grid.shape
        return views.reshape(n_elev, n_azim, *self.view_hw, *pano.shape[2:])


@lru_cache(maxsize=4)
def projector_for(grid: GridSpec, fov_deg: float, view_hw: tuple[int, int], pano_hw: tuple[int, int]) -> ViewProjector:
    """The cached projector for one configuration (a worker keeps its maps between panoramas)."""
    return ViewProjector(grid, float(fov_deg), tuple(view_hw), tuple(pano_hw))


def project_views(pano: np.ndarray, grid: GridSpec, fov_deg: float, view_hw: tuple[int, int]) -> np.ndarray:
    """Render the whole grid of views of ``pano`` (H, W[, C]), reusing maps across calls."""
    return projector_for(grid, fov_deg, tuple(view_hw), pano.shape[:2]).project(pano)
