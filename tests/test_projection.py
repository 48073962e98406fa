"""Equirectangular -> perspective projection: conventions, pole handling, and agreement with
an independent implementation (py360convert) on the real fixture panoramas."""

from __future__ import annotations

import cv2
import numpy as np
import py360convert
import pytest

from lar_cli.data.projection import (
    pad_panorama,
    project_views,
    projector_for,
    sun360_grid,
)
from lar_cli.data.viewgrid import GridSpec

VIEW = 48


def _py360_equivalent_fov(fov_deg: float, width: int) -> float:
    """py360convert spans the fov between the outer pixel CENTRES; we span it between the outer
    pixel EDGES. This is the py360convert fov that samples exactly our rays."""
    half = np.tan(np.deg2rad(fov_deg) / 2) * (width - 1) / width
    return float(2 * np.rad2deg(np.arctan(half)))


def _py360_view(pano: np.ndarray, elev: float, azim: float, fov: float) -> np.ndarray:
    """py360convert only takes elevations in [-90, 90]; past the pole the same camera is the
    mirrored elevation, half a turn around, rolled upside down."""
    fov_p = _py360_equivalent_fov(fov, VIEW)
    if abs(elev) <= 90:
        return py360convert.e2p(pano, fov_p, azim, elev, (VIEW, VIEW))
    mirrored = np.sign(elev) * 180 - elev
    return py360convert.e2p(pano, fov_p, azim + 180, mirrored, (VIEW, VIEW), in_rot_deg=180)


def _direction_panorama(h: int = 128) -> np.ndarray:
    """A float panorama whose pixels hold their own unit direction (x right, y up, z centre)."""
    w = 2 * h
    lon = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    lat = (0.5 - (np.arange(h) + 0.5) / h) * np.pi
    lon, lat = np.meshgrid(lon, lat)
    dirs = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)
    return dirs.astype(np.float32)


def test_same_views_as_py360convert_on_real_panoramas(fixture_panoramas):
    grid = sun360_grid()
    files = sorted(fixture_panoramas.glob("*.jpg"))
    assert len(files) >= 8
    for path in files:
        pano = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        views = project_views(pano, grid, 45.0, (VIEW, VIEW))
        for i, elev in enumerate(grid.elevations_deg):
            for j in (0, 4, 9):  # azimuths 0, 120, 270
                ref = _py360_view(pano, elev, grid.azimuths_deg[j], 45.0)
                diff = np.abs(ref.astype(np.float64) - views[i, j]).mean()
                pose = f"elev {elev} azim {grid.azimuths_deg[j]}"
                assert diff < 1.0, f"{path.name} {pose}: {diff:.2f}"


def test_fov_convention_matters_for_the_comparison(fixture_panoramas):
    """Guard against a vacuous comparison: an off-by-one-pixel fov is visibly different."""
    pano = cv2.imread(str(fixture_panoramas / "city.jpg"))
    ours = project_views(pano, sun360_grid(), 45.0, (VIEW, VIEW))[5, 0]
    naive = py360convert.e2p(pano, 45.0, 0.0, 0.0, (VIEW, VIEW))
    exact = py360convert.e2p(pano, _py360_equivalent_fov(45.0, VIEW), 0.0, 0.0, (VIEW, VIEW))
    d_naive = np.abs(naive.astype(float) - ours).mean()
    d_exact = np.abs(exact.astype(float) - ours).mean()
    assert d_exact < 0.5 < d_naive


def test_grid_layout_of_the_paper():
    grid = sun360_grid()
    assert grid.shape == (12, 12)
    assert grid.elevations_deg[5] == 0.0 and grid.elevations_deg[0] == -150.0
    assert grid.elevations_deg[-1] == 180.0
    assert grid.azimuths_deg == tuple(30.0 * j for j in range(12))
    assert grid.wrap_elev and grid.wrap_azim


def test_pose_conventions_on_a_direction_panorama():
    pano = _direction_panorama()
    grid = GridSpec((0.0, 30.0, 120.0), (0.0, 90.0), True, True)
    views = project_views(pano, grid, 45.0, (33, 33))
    centre = lambda v: v[16, 16] / np.linalg.norm(v[16, 16])  # noqa: E731
    np.testing.assert_allclose(centre(views[0, 0]), [0, 0, 1], atol=0.02)  # centre column
    np.testing.assert_allclose(centre(views[0, 1]), [1, 0, 0], atol=0.02)  # +azimuth = right
    np.testing.assert_allclose(centre(views[1, 0]), [0, 0.5, 0.866], atol=0.02)  # +elev = up
    np.testing.assert_allclose(centre(views[2, 0]), [0, 0.866, -0.5], atol=0.02)  # over the pole
    # Right of the image is further right in the world (the view is not mirrored) ...
    assert views[0, 0][16, -1, 0] > 0.3 > -0.3 > views[0, 0][16, 0, 0]
    # ... and past the zenith the camera is upside down: its top row looks lower than its centre.
    assert views[2, 0][0, 16, 1] < views[2, 0][16, 16, 1]
    assert views[1, 0][0, 16, 1] > views[1, 0][16, 16, 1]


def test_horizontal_fov_spans_the_outer_pixel_edges():
    pano = _direction_panorama(256)
    grid = GridSpec((0.0,), (0.0,), True, True)
    w = 40
    view = project_views(pano, grid, 60.0, (w, w))[0, 0]
    half_angle = np.rad2deg(np.arctan2(view[w // 2, -1, 0], view[w // 2, -1, 2]))
    expected = np.rad2deg(np.arctan(np.tan(np.deg2rad(30.0)) * (w - 1) / w))
    assert abs(half_angle - expected) < 0.3


def test_padding_wraps_columns_and_crosses_the_poles():
    pano = np.arange(4 * 8).reshape(4, 8)
    padded = pad_panorama(pano)
    np.testing.assert_array_equal(padded[1:-1, 0], pano[:, -1])
    np.testing.assert_array_equal(padded[1:-1, -1], pano[:, 0])
    np.testing.assert_array_equal(padded[0, 1:-1], np.roll(pano[0], 4))
    np.testing.assert_array_equal(padded[-1, 1:-1], np.roll(pano[-1], 4))


def test_maps_are_built_once_per_panorama_size():
    grid = sun360_grid(4, 4)
    a = projector_for(grid, 45.0, (16, 16), (64, 128))
    assert projector_for(grid, 45.0, (16, 16), (64, 128)) is a
    assert projector_for(grid, 45.0, (16, 16), (32, 64)) is not a
    with pytest.raises(ValueError, match="projector built for"):
        a.project(np.zeros((32, 64, 3), np.uint8))
