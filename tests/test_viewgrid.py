"""The view-grid format: round trip, validation errors that name file and key, lar info."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from lar_cli.core.errors import LarError
from lar_cli.data.viewgrid import (
    GridSpec,
    SplitData,
    ViewGridMeta,
    open_viewgrid,
    write_viewgrid,
)
from tests.conftest import run_cli


def _meta(classes=("a", "b", "c"), dim=8) -> ViewGridMeta:
    return ViewGridMeta(
        dataset="toy",
        grid=GridSpec((-30.0, 0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True),
        classes=list(classes),
        feature_dim=dim,
        motions=np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]]),
        default_T=3,
        provenance={"lar_version": "test", "created": "now", "config": "{}"},
    )


def _split(n: int, rng: np.random.Generator, dim=8, valid=False) -> SplitData:
    return SplitData(
        feats=rng.normal(size=(n, 3, 4, dim)).astype(np.float16),
        labs=rng.integers(0, 3, size=n),
        ids=[f"inst{i}" for i in range(n)],
        valid=rng.random((n, 3, 4)) > 0.2 if valid else None,
    )


@pytest.fixture
def toy_file(tmp_path):
    rng = np.random.default_rng(0)
    splits = {"train": _split(5, rng), "val": _split(2, rng), "test": _split(3, rng)}
    path = tmp_path / "toy.h5"
    write_viewgrid(path, _meta(), splits)
    return path, splits


def test_round_trip_keeps_arrays_and_metadata(toy_file):
    path, splits = toy_file
    grid = open_viewgrid(path)
    assert grid.sizes == {"train": 5, "val": 2, "test": 3}
    assert grid.meta.grid.shape == (3, 4) and grid.meta.grid.wrap_azim and not grid.meta.grid.wrap_elev
    assert grid.meta.classes == ["a", "b", "c"]
    assert grid.meta.motions.shape == (5, 2)
    train = grid.load_split("train")
    assert train.feats.dtype == np.float16
    np.testing.assert_array_equal(train.feats, splits["train"].feats)
    np.testing.assert_array_equal(train.labs, splits["train"].labs)
    assert train.ids == splits["train"].ids
    assert train.valid is None


def test_chunks_hold_one_instance_uncompressed(toy_file):
    path, _ = toy_file
    with h5py.File(path) as handle:
        dset = handle["train/feats"]
        assert dset.chunks == (1, 3, 4, 8)
        assert dset.compression is None


def test_valid_mask_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    splits = {s: _split(4, rng, valid=True) for s in ("train", "val", "test")}
    write_viewgrid(tmp_path / "v.h5", _meta(), splits)
    loaded = open_viewgrid(tmp_path / "v.h5").load_split("test")
    np.testing.assert_array_equal(loaded.valid, splits["test"].valid)


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (lambda h: h.attrs.__setitem__("format_version", 99), "format_version"),
        (lambda h: h["train/labs"].__setitem__(0, 7), "/train/labs"),
        (lambda h: h["test/feats"].__setitem__((0, 0, 0, 0), np.nan), "/test/feats"),
        (lambda h: h.attrs.__delitem__("motions"), "motions"),
        (lambda h: h.__delitem__("val/ids"), "/val/ids"),
    ],
)
def test_validation_names_file_and_key(toy_file, corrupt, message):
    path, _ = toy_file
    with h5py.File(path, "a") as handle:
        corrupt(handle)
    with pytest.raises(LarError) as err:
        open_viewgrid(path)
    text = str(err.value)
    assert str(path) in text and message in text
    assert "\n" not in text


def test_feature_dims_must_agree_across_splits(tmp_path):
    rng = np.random.default_rng(2)
    splits = {s: _split(2, rng) for s in ("train", "val", "test")}
    path = tmp_path / "f.h5"
    write_viewgrid(path, _meta(), splits)
    with h5py.File(path, "a") as handle:
        del handle["val/feats"]
        handle.create_dataset("val/feats", data=np.zeros((2, 3, 4, 5), np.float16))
    with pytest.raises(LarError, match="/val/feats"):
        open_viewgrid(path)


def test_not_hdf5_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("hello")
    result = run_cli("info", bad, expect=2)
    assert "bad.h5" in result.output and "HDF5" in result.output
    assert "Traceback" not in result.output


def test_info_prints_shapes_classes_and_counts(toy_file):
    path, _ = toy_file
    out = run_cli("info", path).output
    assert "3 elevations x 4 azimuths" in out
    assert "train 5, val 2, test 3" in out
    assert "a, b, c" in out


def test_version_and_help():
    assert "lar" in run_cli("--version").output
    assert "prepare" in run_cli("--help").output
