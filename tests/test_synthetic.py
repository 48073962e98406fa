"""The built-in benchmark: deterministic, valid, and shaped so that looking well matters."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import scipy.io

from lar_cli.core.errors import LarError
from lar_cli.data.projection import sun360_grid
from lar_cli.data.synthetic import (
    class_signatures,
    write_synthetic_panoramas,
    write_synthetic_viewgrid,
)
from lar_cli.data.viewgrid import open_viewgrid
from tests.conftest import run_cli

N_CLASSES = 10


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    path = tmp_path_factory.mktemp("syn") / "bench.h5"
    write_synthetic_viewgrid(path, instances=1300, classes=N_CLASSES, dim=64, seed=0, quiet=True)
    grid = open_viewgrid(path)
    return grid, grid.load_split("train"), grid.load_split("test")


def _ridge(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x = np.c_[x, np.ones(len(x))]
    return np.linalg.solve(x.T @ x + np.eye(x.shape[1]), x.T @ np.eye(N_CLASSES)[y])


def _accuracy(weights: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    return float(((np.c_[x, np.ones(len(x))] @ weights).argmax(1) == y).mean())


def _views(feats: np.ndarray, elev: np.ndarray, azim: np.ndarray) -> np.ndarray:
    return feats[np.arange(len(feats)), elev, azim].astype(np.float32)


def test_every_view_together_identifies_the_class_but_one_random_view_does_not(bench):
    _, train, test = bench
    rng = np.random.default_rng(0)
    everything = _ridge(train.feats.astype(np.float32).mean((1, 2)), train.labs)
    acc_all = _accuracy(everything, test.feats.astype(np.float32).mean((1, 2)), test.labs)

    def random_views(split, reps):
        n = len(split) * reps
        idx = np.tile(np.arange(len(split)), reps)
        return split.feats[idx, rng.integers(0, 12, n), rng.integers(0, 12, n)].astype(np.float32), split.labs[idx]

    one_view = _ridge(*random_views(train, 10))
    acc_one = _accuracy(one_view, *random_views(test, 1))
    assert acc_all > 0.9
    assert acc_one < 0.5
    assert acc_all > acc_one + 0.4


def test_informative_content_sits_at_the_horizon(bench):
    grid, train, test = bench
    rng = np.random.default_rng(1)
    horizon = grid.meta.grid.elevations_deg.index(0.0)
    pole = grid.meta.grid.elevations_deg.index(90.0)
    n = len(train)
    per_row = {}
    for row in (horizon, pole):
        model = _ridge(_views(train.feats, np.full(n, row), rng.integers(0, 12, n)), train.labs)
        per_row[row] = _accuracy(
            model, _views(test.feats, np.full(len(test), row), rng.integers(0, 12, len(test))), test.labs
        )
    assert per_row[horizon] > 0.35
    assert per_row[pole] < 0.25
    assert per_row[horizon] > 2 * per_row[pole]


def test_one_object_is_shared_by_several_categories():
    sig = class_signatures(26, 14, np.random.default_rng(0))
    assert len({tuple(s) for s in sig}) == 26  # every category distinct
    usage = np.bincount(sig.ravel(), minlength=14)
    assert usage.min() >= 2  # no object gives the category away on its own


def test_same_seed_same_file_other_seed_other_file(tmp_path):
    paths = [tmp_path / f"{name}.h5" for name in ("a", "b", "c")]
    for path, seed in zip(paths, (5, 5, 6)):
        write_synthetic_viewgrid(path, instances=60, classes=4, dim=16, seed=seed, quiet=True)
    a, b, c = (open_viewgrid(p).load_split("train") for p in paths)
    np.testing.assert_array_equal(a.feats, b.feats)
    np.testing.assert_array_equal(a.labs, b.labs)
    assert not np.array_equal(a.feats, c.feats)


def test_grid_follows_the_paper():
    grid = sun360_grid()
    assert grid.shape == (12, 12)
    assert np.diff(grid.elevations_deg).tolist() == [30.0] * 11
    assert 0.0 in grid.elevations_deg and grid.wrap_elev and grid.wrap_azim


def test_cli_features_only_writes_a_valid_file_with_provenance(tmp_path):
    out = tmp_path / "f.h5"
    run_cli(
        "prepare",
        "synthetic",
        out,
        "--features-only",
        "--instances",
        40,
        "--classes",
        4,
        "--grid",
        "4x6",
        "--dim",
        8,
        "--seed",
        3,
        "--quiet",
    )
    grid = open_viewgrid(out)
    assert grid.meta.grid.shape == (4, 6) and grid.meta.feature_dim == 8
    assert sum(grid.sizes.values()) == 40
    assert '"seed": 3' in grid.meta.provenance["config"]
    info = run_cli("info", out).output
    assert "4 elevations x 6 azimuths" in info


def test_cli_raw_mode_writes_panoramas_and_turntable(tmp_path):
    run_cli(
        "prepare",
        "synthetic",
        tmp_path,
        "--categories",
        3,
        "--per-category",
        2,
        "--pano-size",
        "128x64",
        "--objects",
        4,
        "--quiet",
    )
    jpgs = sorted((tmp_path / "panoramas").glob("*/*.jpg"))
    assert len(jpgs) == 6 and len({p.parent.name for p in jpgs}) == 3
    image = cv2.imread(str(jpgs[0]))
    assert image.shape == (64, 128, 3)
    train = scipy.io.loadmat(tmp_path / "germs" / "train.mat")
    test = scipy.io.loadmat(tmp_path / "germs" / "test.mat")
    for mat in (train, test):
        n = mat["data"].shape[0]
        assert mat["joints"].shape == mat["labels"].shape == mat["track"].shape == (n, 1)
        assert mat["labels"].min() == 1 and mat["labels"].max() == 4  # 1-based, MATLAB style
    assert not set(train["track"].ravel()) & set(test["track"].ravel())


def test_panoramas_put_objects_at_the_horizon(tmp_path):
    root = write_synthetic_panoramas(tmp_path, categories=2, per_category=3, pano_size=(256, 128), seed=0, quiet=True)
    images = np.stack([cv2.imread(str(p)).astype(np.float32) for p in sorted(root.glob("*/*.jpg"))])
    saturation = images.max(-1) - images.min(-1)  # objects are saturated colours, backgrounds are not
    band = saturation[:, 48:80].mean()
    caps = np.concatenate([saturation[:, :20], saturation[:, -20:]], 1).mean()
    assert band > caps


@pytest.mark.parametrize(
    "args, message",
    [
        (["--features-only", "--grid", "12"], "--grid"),
        (["--pano-size", "300x300"], "2:1"),
        (["--features-only", "--instances", "5", "--classes", "26"], "too few"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path, args, message):
    out = tmp_path / ("x.h5" if "--features-only" in args else "raw")
    result = run_cli("prepare", "synthetic", out, *args, expect=2)
    assert message in result.output and "Traceback" not in result.output


def test_turntable_prepares_into_a_grid_where_some_angles_are_missing(tmp_path):
    """Synthetic turntable -> `lar prepare germs` end to end; its facets reward looking around."""
    run_cli(
        "prepare",
        "synthetic",
        tmp_path,
        "--categories",
        2,
        "--per-category",
        1,
        "--pano-size",
        "64x32",
        "--objects",
        12,
        "--quiet",
    )
    out = tmp_path / "germs.h5"
    run_cli("prepare", "germs", tmp_path / "germs", out, "--bins", 12, "--quiet")
    grid = open_viewgrid(out)
    assert grid.meta.grid.shape == (1, 12) and len(grid.meta.classes) == 12
    assert grid.sizes["test"] == 12 * 3  # 3 test videos per object
    assert grid.meta.proprio_axis == "azimuth"
    train, test = grid.load_split("train"), grid.load_split("test")
    assert train.valid is not None and not train.valid.all() and train.valid.mean() > 0.5

    def fit(x, y):
        x = np.c_[x, np.ones(len(x))]
        return np.linalg.solve(x.T @ x + np.eye(x.shape[1]), x.T @ np.eye(12)[y])

    def acc(w, x, y):
        return float(((np.c_[x, np.ones(len(x))] @ w).argmax(1) == y).mean())

    def masked_mean(split):
        v = split.valid[:, 0, :, None]
        return (split.feats[:, 0].astype(np.float32) * v).sum(1) / v.sum(1)

    def one_valid_view(split, rng):
        idx = [rng.choice(np.flatnonzero(row)) for row in split.valid[:, 0]]
        return split.feats[np.arange(len(split)), 0, idx].astype(np.float32)

    rng = np.random.default_rng(0)
    acc_all = acc(fit(masked_mean(train), train.labs), masked_mean(test), test.labs)
    single = fit(np.concatenate([one_valid_view(train, rng) for _ in range(10)]), np.tile(train.labs, 10))
    acc_one = acc(single, one_valid_view(test, rng), test.labs)
    assert acc_all > acc_one + 0.15


def test_a_failed_jpeg_encode_is_an_error_and_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "imencode", lambda *args: (False, np.zeros(0, np.uint8)))
    with pytest.raises(LarError, match="could not encode"):
        write_synthetic_panoramas(tmp_path, categories=2, per_category=1, pano_size=(64, 32), quiet=True)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]
