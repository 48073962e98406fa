"""The oracle row of the built-in benchmark v2: the oracle's moves read out through a
random-recurrent run, in lar eval's table and in lar show's picture, on the files that record
their scenes (features-only, and prepared from the benchmark's panoramas) and nowhere else."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.data.synthetic import oracle_tours, scene_layouts, write_synthetic_panoramas, write_synthetic_viewgrid
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation import evaluate_run
from lar_cli.methods import get_method
from tests.conftest import run_cli

TRAIN = ("--set", "max_epochs=6", "--set", "hidden=32", "--set", "motion_dim=8", "--set", "val_starts=2")


@pytest.fixture(scope="module")
def v2_run(tmp_path_factory):
    """A features-only v2 file (400 scenes, 8 classes) and a random-recurrent run on it."""
    folder = tmp_path_factory.mktemp("oracle")
    data = write_synthetic_viewgrid(folder / "v2.h5", instances=400, classes=8, dim=48, seed=3, quiet=True)
    run_cli("train", data, "--method", "random-recurrent", "--out", folder / "rr", *TRAIN, "--quiet")
    return data, folder / "rr"


def test_the_oracle_row_walks_the_oracles_tours(v2_run):
    data, run = v2_run
    grid = open_viewgrid(data)
    test = grid.load_split("test")
    env = ViewGridEnv(test, grid.meta)
    instances = torch.arange(env.n_instances)
    starts = env.random_starts(instances, torch.Generator().manual_seed(5))
    rollout = get_method("oracle-moves").load_agent(RunDir(run)).rollout(env, instances, starts, 5)
    start_cells = (starts[:, 0] * env.n_azim + starts[:, 1]).numpy()
    tours = oracle_tours(
        scene_layouts(grid.meta, test.ids), grid.meta.grid, grid.meta.motions, instances.numpy(), start_cells, 5
    )
    visited = rollout.poses[..., 0] * env.n_azim + rollout.poses[..., 1]
    np.testing.assert_array_equal(visited.numpy(), tours)


def test_lar_eval_shows_the_oracle_row_as_a_reference_never_the_best(v2_run):
    """Through the CLI: the oracle reads the same recogniser far better than random moves, and
    the table lists it apart, without bold (it is no method)."""
    data, run = v2_run
    table = run_cli("eval", run, "--quiet").stdout
    oracle, random = (json.loads((run / name).read_text()) for name in ("eval-oracle-moves.json", "eval.json"))
    assert oracle["group"] == "reference"
    assert oracle["per_step"][0] == pytest.approx(random["per_step"][0])  # the same first view and recogniser
    assert oracle["per_step"][4] > random["per_step"][4] + 10  # then the views it picks tell far more
    line = next(row for row in table.splitlines() if "Oracle moves" in row)
    assert "Reference" in line and "**" not in line


def test_files_without_scenes_have_no_oracle_row(tmp_path):
    data = write_synthetic_viewgrid(tmp_path / "v1.h5", instances=90, classes=3, dim=16, version=1, quiet=True)
    run_cli("train", data, "--method", "random-recurrent", "--out", tmp_path / "rr", *TRAIN, "--quiet")
    out = run_cli("eval", tmp_path / "rr", "--quiet").stdout
    assert "Random views (recurrent)" in out and "Oracle" not in out
    bad = run_cli("show", tmp_path / "rr", "--method", "oracle-moves", "--out", tmp_path / "o.png", expect=2)
    assert "v1.h5" in bad.output and "scene layouts" in bad.output and "Traceback" not in bad.output
    assert not (tmp_path / "o.png").exists()


def test_panoramas_record_their_scenes_and_lar_show_draws_the_oracle(tmp_path, fixture_panoramas):
    raw = write_synthetic_panoramas(tmp_path / "raw", categories=3, per_category=8, seed=1, quiet=True)
    data = tmp_path / "pano.h5"
    run_cli("prepare", "sun360", raw, data, "--backbone", "hog", "--view-size", "32", "--thumbnails", "16", "--quiet")
    recipe = json.loads((raw / "recipe.json").read_text())
    grid = open_viewgrid(data)
    assert grid.meta.scenes["layouts"] == recipe["layouts"]
    test = grid.load_split("test")
    layout = scene_layouts(grid.meta, test.ids)
    assert layout.kinds.tolist() == [recipe["layouts"][i]["kinds"] for i in test.ids]
    run_cli("train", data, "--method", "random-recurrent", "--out", tmp_path / "rr", *TRAIN, "--quiet")
    picture = tmp_path / "oracle.png"
    run_cli("show", tmp_path / "rr", "--method", "oracle-moves", "--instances", "2", "--out", picture)
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # real panoramas come without a recipe: their file records no scenes
    real_root, real = tmp_path / "real", tmp_path / "real.h5"
    for i, photo in enumerate(sorted(fixture_panoramas.glob("*.jpg"))):
        (real_root / f"place{i % 2}").mkdir(parents=True, exist_ok=True)
        shutil.copy(photo, real_root / f"place{i % 2}")
    run_cli(
        "prepare", "sun360", real_root, real, "--backbone", "pixels", "--view-size", "16", "--grid", "2x3", "--quiet"
    )
    assert open_viewgrid(real).meta.scenes == {}


def test_random_moves_give_the_oracle_no_row_of_its_own(v2_run):
    """Shown random moves, the oracle's row would be random-recurrent's again under the oracle's
    name: `lar eval --moves random` leaves it out and keeps the run's own row."""
    data, run = v2_run
    table = run_cli("eval", run, "--moves", "random", "--split", "val", "--quiet").stdout
    rows = [row for row in table.splitlines() if row.startswith("|")]
    assert any("Random views (recurrent)" in row and "(random moves)" in row for row in rows)
    assert "Oracle" not in table
    with pytest.raises(LarError, match="'oracle-moves' has no recogniser that can be shown random moves"):
        evaluate_run(run, method="oracle-moves", moves="random")
