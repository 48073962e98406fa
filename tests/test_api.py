"""lar_cli.api, the Python API (docs/api.md): the docs' example runs as written, and each name
does what the commands it stands beside do (lar eval's numbers, lar show's episodes and picture,
lar prepare sun360's features)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lar_cli import api
from lar_cli.app import train_run
from lar_cli.core.errors import LarError
from lar_cli.data.motions import axis_motions
from lar_cli.data.sun360 import load_panorama
from lar_cli.data.viewgrid import GridSpec, ViewGridMeta, write_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation import evaluate_run
from lar_cli.evaluation.pictures import chosen_views, pick_instances, show_run
from tests._train_data import one_row_scenes
from tests.conftest import REPO, watch_test_split
from tests.evalkit import CLASSES, make_run, toy_grid, toy_split

DOCS = REPO / "docs" / "api.md"


def docs_example() -> str:
    """The one ```python block of docs/api.md that loads a run: the example."""
    blocks = re.findall(r"```python\n(.*?)```", DOCS.read_text(encoding="utf-8"), flags=re.S)
    [example] = [block for block in blocks if "api.load_run" in block]
    return example


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> tuple[Path, dict]:
    """The folder the docs' example ran in (raw/, tiny.h5, run/, views.png) and its variables."""
    folder = tmp_path_factory.mktemp("example")
    names: dict = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)
        patch.setenv("LAR_OFFLINE", "1")
        patch.setenv("LAR_CACHE_DIR", str(folder / "lar-cache"))
        exec(compile(docs_example(), str(DOCS), "exec"), names)
    return folder, names


@pytest.fixture
def run(example) -> api.Run:
    return api.load_run(example[0] / "run")


@pytest.fixture
def data(example) -> api.Data:
    return api.open_data(example[0] / "tiny.h5")


def one_line_error(match: str, call, *args, **kwargs) -> str:
    """The LarError ``call`` raises: one line, holding ``match``."""
    with pytest.raises(LarError, match=re.escape(match)) as caught:
        call(*args, **kwargs)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_the_example_in_docs_api_runs_as_written(example):
    folder, names = example
    assert Image.open(folder / "views.png").size[0] > 300
    looks, scores, mine = names["looks"], names["scores"], names["mine"]
    assert looks.probabilities.shape == (2, 3, 3) and len(scores.per_step) == 3
    assert mine.poses[0, 0].tolist() == [1, 0] and mine.labels is None


def test_open_data_reads_only_the_split_asked_for(example, monkeypatch):
    folder, _ = example
    watch_test_split(monkeypatch, fail=True)
    val = api.open_data(folder / "tiny.h5", "val")
    assert val.split == "val" and len(val) == 3 == len(val.ids) == len(val.labels)
    assert val.classes == ["alley", "beach", "cave"] and val.arrays.feats.shape == (3, 3, 4, 388)
    one_line_error("unknown split 'tset'", api.open_data, folder / "tiny.h5", "tset")
    assert str(folder / "nope.h5") in one_line_error("no such file", api.open_data, folder / "nope.h5")


def test_load_run_reads_what_the_run_records(example, run, tmp_path):
    folder, _ = example
    assert run.method.name == "active-rnn" and run.T == 3 and run.config["seed"] == 0
    assert run.data_path == (folder / "tiny.h5").resolve() and run.meta.grid.shape == (3, 4)
    assert run.meta.backbone == "hog" and run.device == "cpu"
    one_line_error("not a lar run directory", api.load_run, tmp_path)
    one_line_error("method 'chance' cannot read run", api.load_run, folder / "run", method="chance")


def test_look_gives_a_posterior_after_each_step_and_moves_the_grid_allows(run, data):
    looks = run.look(data)  # every test instance, seeded random starts
    n_elev, n_azim = data.meta.grid.shape
    assert looks.probabilities.shape == (len(data), 3, 3) and looks.poses.shape == (len(data), 3, 2)
    np.testing.assert_allclose(looks.probabilities.sum(-1), 1, atol=1e-5)
    assert (looks.probabilities >= 0).all()
    assert ((looks.poses >= 0) & (looks.poses < [n_elev, n_azim])).all()
    env = ViewGridEnv(data.arrays, data.meta)
    cells = torch.as_tensor(looks.poses[..., 0] * n_azim + looks.poses[..., 1])
    landings = env.move_cells(cells[:, :-1, None], torch.arange(env.n_moves))  # (B, T - 1, M)
    assert (landings == cells[:, 1:, None]).any(-1).all()  # each step one of the file's moves
    assert looks.predicted.tolist() == looks.probabilities.argmax(-1).tolist()
    assert looks.labels.tolist() == data.labels.tolist() and looks.ids == data.ids
    elevations, azimuths = np.array(data.meta.grid.elevations_deg), np.array(data.meta.grid.azimuths_deg)
    assert np.array_equal(looks.angles_deg[..., 0], elevations[looks.poses[..., 0]])
    assert np.array_equal(looks.angles_deg[..., 1], azimuths[looks.poses[..., 1]])


def test_look_starts_where_told_and_a_shorter_look_is_the_first_steps(run, data):
    given = run.look(data, instances=[2, 0], starts=[(1, 3), (0, 0)])
    assert given.instances.tolist() == [2, 0] and given.poses[:, 0].tolist() == [[1, 3], [0, 0]]
    assert (run.look(data, starts=(2, 1)).poses[:, 0] == [2, 1]).all()
    short = run.look(data, T=2, seed=4)
    full = run.look(data, seed=4)
    assert np.array_equal(short.poses, full.poses[:, :2])
    np.testing.assert_allclose(short.probabilities, full.probabilities[:, :2], atol=1e-6)
    again = run.look(data, seed=4)
    assert np.array_equal(again.poses, full.poses) and np.array_equal(again.probabilities, full.probabilities)


def test_look_gives_the_episodes_lar_show_draws_and_draw_its_picture(example, run, data, tmp_path):
    folder, _ = example
    shown = chosen_views(folder / "run", instances=2, seed=3)
    looks = run.look(data, instances=pick_instances(len(data), 2, seed=3), seed=3)
    assert np.array_equal(looks.instances, shown.instances) and np.array_equal(looks.poses, shown.poses)
    assert looks.predicted_names == shown.beliefs and np.array_equal(looks.seen_views(), shown.views)
    ours, theirs = tmp_path / "api.png", tmp_path / "show.png"
    assert api.draw(looks, ours) == ours
    show_run(folder / "run", theirs, instances=2, seed=3)
    assert np.array_equal(np.asarray(Image.open(ours)), np.asarray(Image.open(theirs)))


def test_evaluate_gives_the_numbers_lar_eval_computes(example, run, data):
    folder, _ = example
    scores = api.evaluate(run, data)
    record = evaluate_run(folder / "run", steps=(1, 2, 3))
    assert scores.task == "recognition" and scores.per_step == record["per_step"]
    assert scores.n_episodes == record["n_episodes"] == len(data) * 12  # every start of the 3 x 4 grid
    sampled = api.evaluate(run, data, starts=2, greedy=False, seed=1)
    assert sampled.per_step == evaluate_run(folder / "run", starts=2, greedy=False, seed=1)["per_step"]
    assert sampled.n_episodes == 2 * len(data)
    val = api.evaluate(run, api.open_data(folder / "tiny.h5", "val"))
    assert val.per_step == evaluate_run(folder / "run", split="val")["per_step"]


def test_a_prepared_panorama_looked_at_gives_the_file_s_features_and_episode(example, run, data):
    folder, _ = example
    for i, name in enumerate(data.ids):
        path = folder / "raw" / "panoramas" / name
        assert np.array_equal(run.panorama_features(path), data.arrays.feats[i]), name
    path = folder / "raw" / "panoramas" / data.ids[1]
    mine = run.look_at_panorama(path, start=(2, 3))
    same = run.look(data, instances=[1], starts=(2, 3))
    assert np.array_equal(mine.poses, same.poses) and np.array_equal(mine.probabilities, same.probabilities)
    assert mine.ids == [str(path)] and mine.labels is None
    as_array = run.look_at_panorama(load_panorama(path), start=(2, 3), label=data.classes[data.labels[1]])
    assert np.array_equal(as_array.probabilities, mine.probabilities) and as_array.labels.tolist() == [data.labels[1]]
    assert as_array.seen_views().shape == (1, 3, 32, 32, 3)


def test_draw_marks_a_panorama_of_one_s_own_unlabelled(example, run, tmp_path):
    folder, names = example
    out = api.draw(names["mine"], tmp_path / "mine.png")
    assert Image.open(out).size[0] > 300


def test_bad_looks_are_one_line_errors(example, run, data, tmp_path):
    tiny = str(data.path)
    assert tiny in one_line_error("instance 6 is outside 0..5", run.look, data, instances=[6])
    one_line_error("instances must be a non-empty list", run.look, data, instances=[])
    one_line_error("start (3, 0) is outside the 3 x 4 grid", run.look, data, starts=(3, 0))
    one_line_error("starts must be one pose", run.look, data, instances=[0, 1], starts=[(0, 0)] * 3)
    one_line_error("T=4: run", run.look, data, T=4)
    toy = api.open_data(toy_grid(tmp_path / "toy.h5"))
    message = one_line_error("pose grid, moves, feature dimension, classes differ", run.look, toy)
    assert message.startswith(str(toy.path)) and str(example[0] / "run") in message
    one_line_error("differ", api.evaluate, run, toy)


def test_bad_panoramas_are_one_line_errors(run, tmp_path):
    one_line_error("(H, 2H, 3), not uint8 (32, 32, 3)", run.look_at_panorama, np.zeros((32, 32, 3), np.uint8))
    one_line_error("not float32", run.look_at_panorama, np.zeros((32, 64, 3), np.float32))
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    assert str(text) in one_line_error("cannot be decoded", run.look_at_panorama, text)
    one_line_error("no such panorama file", run.look_at_panorama, tmp_path / "gone.jpg")
    one_line_error("label 'dog' is none of run", run.look_at_panorama, np.zeros((32, 64, 3), np.uint8), label="dog")


def test_starts_on_missing_views_and_files_without_thumbnails_are_refused(tmp_path):
    masked = toy_grid(tmp_path / "masked.h5", with_valid=True)
    run = api.load_run(make_run(tmp_path / "run", masked, "chance"))
    data = api.open_data(masked)
    i, e, a = (int(x[0]) for x in np.nonzero(~data.arrays.valid))
    one_line_error(f"start ({e}, {a}) of instance {i} is a view it lacks", run.look, data, instances=[i], starts=(e, a))
    looks = run.look(data, instances=[0, 1])
    assert data.arrays.valid[looks.instances[:, None], looks.poses[..., 0], looks.poses[..., 1]].all()
    assert str(masked) in one_line_error("stores no view thumbnails", api.draw, looks, tmp_path / "v.png")


def test_a_panorama_needs_a_file_rendered_from_panoramas_and_its_backbone(tmp_path, fixture_panoramas, monkeypatch):
    features_only = toy_grid(tmp_path / "toy.h5")
    run = api.load_run(make_run(tmp_path / "run", features_only, "chance"))
    message = one_line_error(
        "holds no views rendered from panoramas", run.look_at_panorama, fixture_panoramas / "city.jpg"
    )
    assert message.startswith(str(features_only))
    cnn = tmp_path / "cnn.h5"
    rng = np.random.default_rng(0)
    grid = GridSpec((-30.0, 0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True)  # the toy split's
    meta = ViewGridMeta(
        "cnn", grid, CLASSES, 3, axis_motions(1), 2, backbone="googlenet", fov_deg=45.0, view_size=(16, 16)
    )
    write_viewgrid(cnn, meta, {s: toy_split(rng, 6, False, False) for s in ("train", "val", "test")})
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))  # no weights cached there
    cnn_run = api.load_run(make_run(tmp_path / "cnn-run", cnn, "chance"))
    one_line_error(
        "no ImageNet weights for 'googlenet' offline", cnn_run.look_at_panorama, fixture_panoramas / "city.jpg"
    )


def test_a_look_around_run_is_scored_by_its_completion_error(tmp_path):
    scenes = one_row_scenes(tmp_path)
    quick = ("max_epochs=1", "hidden=8", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64")
    run_dir = train_run(scenes, "look-around-random", tmp_path / "look", overrides=quick, quiet=True).path
    run = api.load_run(run_dir)
    scores = api.evaluate(run, api.open_data(scenes))
    assert scores.task == "completion" and scores.per_step == evaluate_run(run_dir)["per_step"]
    one_line_error("is a look-around run (look-around-random)", run.look, api.open_data(scenes))
    one_line_error("is a look-around run", run.look_at_panorama, np.zeros((32, 64, 3), np.uint8))
