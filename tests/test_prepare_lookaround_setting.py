"""The look-around papers' SUN360 setting through ``lar prepare sun360``: 4 x 8 views with the
elevations clamped inside +-90 deg, the 3 x 5 block of moves and T = 4 (``--elevations``,
``--moves``, ``--steps``), what the file records, and how the environment moves on it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch

from lar_cli.data.features import HogExtractor
from lar_cli.data.motions import block_motions
from lar_cli.data.projection import project_views, sun360_grid
from lar_cli.data.sun360 import Sun360Config
from lar_cli.data.viewgrid import GridSpec, open_viewgrid
from lar_cli.env.viewgrid_env import ViewGridEnv
from tests.conftest import run_cli
from tests.test_prepare_sun360 import _categories

LOOKAROUND = ("--grid", "4x8", "--elevations", "clamp", "--moves", "3x5", "--steps", "4", "--thumbnails", "32")
CHEAP = ("--backbone", "hog", "--view-size", "32", "--workers", "0", "--quiet")
CLAMPED = (-67.5, -22.5, 22.5, 67.5)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """Two categories of three small panoramas: train 2, val 2, test 2."""
    return _categories(tmp_path_factory.mktemp("panos"), {"a": 3, "b": 3})


@pytest.fixture(scope="module")
def lookaround(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("la") / "la.h5"
    run_cli("prepare", "sun360", root, out, *LOOKAROUND, *CHEAP)
    return out


def _with(option: str, value: str) -> list[str]:
    """The look-around options with ``option`` set to ``value`` instead."""
    args = list(LOOKAROUND)
    args[args.index(option) + 1] = value
    return args


def _one_line(result) -> str:
    message = result.output.strip()
    assert "\n" not in message and "Traceback" not in message, message
    return message


def test_the_file_holds_the_lookaround_setting(lookaround):
    meta = open_viewgrid(lookaround).meta
    assert meta.grid.shape == (4, 8)
    assert meta.grid.elevations_deg == CLAMPED
    assert meta.grid.azimuths_deg == tuple(45.0 * j for j in range(8))
    assert (meta.grid.wrap_elev, meta.grid.wrap_azim) == (False, True)
    assert meta.motions.shape == (15, 2)
    np.testing.assert_array_equal(meta.motions, block_motions(1, 2))
    assert {tuple(m) for m in meta.motions.tolist()} == {(de, da) for de in (-1, 0, 1) for da in range(-2, 3)}
    assert meta.default_T == 4 and meta.proprio_axis == "elevation"
    with h5py.File(lookaround, "r") as handle:  # as written, not only as read back
        assert handle.attrs["wrap"].tolist() == [False, True]
        assert handle.attrs["elevations_deg"].tolist() == list(CLAMPED)
        assert handle["train/views"].shape[1:] == (4, 8, 32, 32, 3)
    config = json.loads(meta.provenance["config"])
    assert (config["elevations"], config["moves"], config["steps"], config["grid"]) == ("clamp", [3, 5], 4, [4, 8])


def test_the_clamped_elevations_are_rendered_not_only_labelled(root, lookaround):
    test = open_viewgrid(lookaround).load_split("test", with_views=True)
    rgb = cv2.cvtColor(cv2.imread(str(root / test.ids[0])), cv2.COLOR_BGR2RGB)
    # the top row, rendered on a grid of that one elevation (not through sun360_grid)
    top = GridSpec((67.5,), tuple(45.0 * j for j in range(8)), wrap_elev=False, wrap_azim=True)
    expected = project_views(rgb, top, 45.0, (32, 32))[0]
    np.testing.assert_array_equal(test.views[0][3], expected)
    assert not np.array_equal(test.views[0][3], test.views[0][2])
    every = project_views(rgb, sun360_grid(4, 8, "clamp"), 45.0, (32, 32)).reshape(-1, 32, 32, 3)
    np.testing.assert_array_equal(test.feats[0], HogExtractor()(every).reshape(4, 8, -1).astype(np.float16))


def test_the_default_command_still_writes_the_papers_wrapping_grid(root, tmp_path):
    out = tmp_path / "paper.h5"
    run_cli("prepare", "sun360", root, out, "--backbone", "hog", "--view-size", "16", "--workers", "0", "--quiet")
    meta = open_viewgrid(out).meta
    assert meta.grid == sun360_grid() and meta.grid.shape == (12, 12)
    assert meta.grid.elevations_deg == tuple(-150.0 + 30 * i for i in range(12))
    assert meta.grid.wrap_elev and meta.grid.wrap_azim
    assert meta.motions.shape == (35, 2)
    np.testing.assert_array_equal(meta.motions, block_motions(2, 3))
    assert meta.default_T == 5
    # the default options record just what files made before these options recorded
    config = json.loads(meta.provenance["config"])
    assert not {"elevations", "moves", "steps"} & config.keys() and config["grid"] == [12, 12]


def test_the_default_job_is_the_job_of_before_and_other_values_are_other_jobs():
    key = Sun360Config().job_key()
    assert not {"elevations", "moves", "steps"} & key.keys()
    assert Sun360Config(elevations="wrap", moves=[5, 7], steps=5).job_key() == key
    for other in ({"elevations": "clamp"}, {"moves": (3, 5)}, {"steps": 4}):
        changed = Sun360Config(**other).job_key()
        assert changed != key and changed[next(iter(other))] == next(iter(other.values()))


@pytest.mark.parametrize(
    "args, message",
    [
        (("--moves", "4x5"), "Error: --moves sizes must be odd and positive (a block centred on staying put), got 4x5"),
        (("--moves", "3x"), "Error: Invalid value for --moves: '3x' is not of the form AxB"),
        (("--moves", "0x5"), "Error: Invalid value for --moves: '0x5'"),
        (("--steps", "0"), "Error: --steps must be at least 1, got 0"),
        (("--elevations", "up"), "Error: Invalid value for '--elevations': 'up' is not one of 'wrap', 'clamp'"),
        (
            ("--grid", "4x8", "--elevations", "clamp", "--moves", "9x5"),
            "Error: --moves 9x5 is larger than --grid 4x8 allows: on its clamped elevation axis a move spans at most 3",
        ),
        (("--grid", "4x8", "--moves", "3x19"), "on its wrapping azimuth axis a move spans at most 8 views"),
    ],
)
def test_bad_values_are_one_line_errors_naming_the_option(tmp_path, args, message):
    result = run_cli("prepare", "sun360", tmp_path, tmp_path / "o.h5", *CHEAP, *args, expect=2)
    assert message in _one_line(result)
    assert not (tmp_path / "o.h5.parts").exists()


def test_a_block_as_large_as_the_clamped_grid_allows_is_taken():
    assert Sun360Config(grid=(4, 8), elevations="clamp", moves=(7, 17)).motions().shape == (7 * 17, 2)
    assert Sun360Config(grid=(2, 3)).moves == (5, 7)  # the default moves on the smallest grids tests use


def test_resume_and_rerun_with_other_moves_steps_or_elevations_are_refused(root, tmp_path, monkeypatch):
    out = tmp_path / "o.h5"

    def fail(*args, **kwargs):
        raise RuntimeError("killed before the final write")

    monkeypatch.setattr("lar_cli.data.sun360.job.write_instances", fail)
    with pytest.raises(RuntimeError, match="killed"):
        run_cli("prepare", "sun360", root, out, *LOOKAROUND, *CHEAP)
    monkeypatch.undo()
    parts = tmp_path / "o.h5.parts"
    assert len(list(parts.glob("*.npz"))) == 6 and not out.exists()
    for option, value in (("--moves", "3x3"), ("--steps", "5"), ("--elevations", "wrap")):
        message = _one_line(run_cli("prepare", "sun360", root, out, *_with(option, value), *CHEAP, expect=2))
        name = option.lstrip("-")
        assert f"o.h5.parts: holds an unfinished job with other options or inputs ({name})" in message
    result = run_cli("prepare", "sun360", root, out, *LOOKAROUND, *CHEAP[:-1])
    assert "resumed: 6 panoramas were already done" in result.output and not parts.exists()
    other = _one_line(run_cli("prepare", "sun360", root, out, *_with("--moves", "1x5"), *CHEAP, expect=2))
    assert "exists, made with other settings or inputs (moves)" in other
    default = _one_line(run_cli("prepare", "sun360", root, out, *LOOKAROUND[:4], *CHEAP, expect=2))
    assert "exists, made with other settings or inputs (moves; steps; thumbnails)" in default


def test_shards_with_other_moves_or_steps_do_not_merge(root, tmp_path):
    def shard(k: int, *extra: str) -> Path:
        path = tmp_path / f"s{k}-{'-'.join(extra)}.h5"
        run_cli("prepare", "sun360", root, path, *LOOKAROUND, *CHEAP, "--shard", f"{k}/2", *extra)
        return path

    first = shard(1)
    moves = _one_line(run_cli("prepare", "merge", first, shard(2, "--moves", "3x3"), tmp_path / "m.h5", expect=2))
    assert "motions differ from the first shard's: not the same job" in moves
    steps = _one_line(run_cli("prepare", "merge", first, shard(2, "--steps", "3"), tmp_path / "m.h5", expect=2))
    assert "default_T differs from the first shard's: not the same job" in steps
    run_cli("prepare", "merge", first, shard(2), tmp_path / "m.h5")
    assert open_viewgrid(tmp_path / "m.h5").meta.grid.elevations_deg == CLAMPED


def _env(path: Path) -> ViewGridEnv:
    grid = open_viewgrid(path)
    return ViewGridEnv(grid.load_split("train"), grid.meta)


def _lands(env: ViewGridEnv, pose: tuple[int, int], move: tuple[int, int]) -> tuple[list[int], list[int]]:
    """Where ``move`` leads from ``pose``, and the displacement it really makes."""
    m = env.motions.tolist().index(list(move))
    cell = env.cell(torch.tensor(pose))
    return env.pose(env.move_cells(cell, torch.tensor(m))).tolist(), env.displacements[cell, m].tolist()


def test_the_camera_stops_at_the_top_and_bottom_rows_and_turns_round(lookaround):
    env = _env(lookaround)
    assert (env.wrap_elev, env.wrap_azim) == (False, True)
    assert _lands(env, (3, 0), (1, 0)) == ([3, 0], [0, 0])  # up from the top row: stays there
    assert _lands(env, (3, 6), (1, 2)) == ([3, 0], [0, 2])  # ... and the azimuth still wraps
    assert _lands(env, (0, 7), (-1, 1)) == ([0, 0], [0, 1])  # down from the bottom row
    assert _lands(env, (2, 4), (1, -2)) == ([3, 2], [1, -2])  # inside the grid a move is itself
    assert _lands(env, (1, 0), (-1, -1)) == ([0, 7], [-1, -1])


def test_a_wrapping_grid_still_goes_over_the_pole(root, tmp_path):
    out = tmp_path / "wrap.h5"
    run_cli("prepare", "sun360", root, out, *LOOKAROUND[:2], "--moves", "3x5", *CHEAP)
    env = _env(out)
    assert (env.wrap_elev, env.wrap_azim) == (True, True)
    assert _lands(env, (3, 0), (1, 0)) == ([0, 0], [1, 0])
