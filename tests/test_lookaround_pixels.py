"""The look-around task completing pixels (docs/lookaround.md): where a file stores thumbnails a
view's target is its thumbnail in [0, 1] and the error is the papers' per-pixel MSE x 1000; where
it does not, features, as before."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from lar_cli.core.runs import RunDir
from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import SPLITS, GridSpec, SplitData, ViewGridMeta, open_viewgrid, write_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.pictures import chosen_views
from lar_cli.methods import get_method
from lar_cli.models import ActiveRecognizer, ModelSpec
from lar_cli.models.parts import Decoder
from lar_cli.training.completion import Truth, completion_errors, episode_truth
from lar_cli.training.completion_targets import grid_targets
from lar_cli.training.loop import load_model
from tests.conftest import run_cli
from tests.evalkit import toy_grid

QUICK = ("max_epochs=2", "hidden=8", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64", "batch_size=4")


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


def _write(path, feats: np.ndarray, views: np.ndarray | None, grid: GridSpec, sizes=(18, 6, 6)):
    """A view grid of (N, E, A, F) features (and (N, E, A, h, w, 3) thumbnails), split in order."""
    meta = ViewGridMeta("pix", grid, ["only"], feats.shape[-1], block_motions(1, 1), default_T=2)
    splits, start = {}, 0
    for name, size in zip(SPLITS, sizes):
        part = slice(start, start + size)
        ids = [f"pix/{i:04d}" for i in range(part.start, part.stop)]
        thumbs = None if views is None else views[part]
        splits[name] = SplitData(feats[part].astype(np.float16), np.zeros(size, np.int64), ids, None, thumbs)
        start += size
    write_viewgrid(path, meta, splits)
    return path


GRID = GridSpec((-30.0, 0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """The evaluation tests' toy grid with 8 x 10 thumbnails, val and test of 3 scenes each
    (the same ids: a split is told apart by its features), and a pixel run on it."""
    folder = tmp_path_factory.mktemp("toy")
    data = toy_grid(folder / "toy.h5", with_views=True, n_test=3)
    run = folder / "pixels"
    run_cli("train", data, "--method", "look-around-random", "--out", run, "--quiet", *_sets(*QUICK, "target=auto"))
    return data, run


@pytest.fixture(scope="module")
def one_scene(tmp_path_factory):
    """The same scene 30 times, every view of its 3 x 4 grid distinct, in features and in 4 x 4
    thumbnails: a decoder can learn its pixels by heart."""
    rng = np.random.default_rng(0)
    feats = np.broadcast_to(rng.normal(size=(3, 4, 12)), (30, 3, 4, 12)).copy()
    views = np.broadcast_to(rng.integers(0, 256, size=(3, 4, 4, 4, 3), dtype=np.uint8), (30, 3, 4, 4, 4, 3))
    return _write(tmp_path_factory.mktemp("one") / "one.h5", feats, views.copy(), GRID)


# ------------------------------------------------------------------------------------- targets


def test_a_pixel_target_is_the_thumbnail_over_255_and_its_error_the_papers_mse():
    rng = np.random.default_rng(1)
    views = rng.integers(0, 256, size=(2, 3, 4, 2, 5, 3), dtype=np.uint8)
    split = SplitData(np.zeros((2, 3, 4, 1), np.float16), np.zeros(2, np.int64), ["a", "b"], None, views)
    env = ViewGridEnv(split, ViewGridMeta("p", GRID, ["only"], 1, block_motions(1, 1), default_T=2))
    decoder = Decoder(8, 1, 12, 30, 1, target="pixels")
    targets = grid_targets(decoder, env, views)
    assert targets.shape == (2, 12, 30)
    assert torch.equal(targets, torch.from_numpy(views).float().reshape(2, 12, 30) / 255)
    assert not list(decoder.buffers())  # a fixed recipe: nothing fitted, nothing saved
    # a completion of 0.5 everywhere, view 11 of scene 1 missing: the mean over the other views
    truth = Truth(targets, torch.ones((2, 12), dtype=torch.bool), torch.arange(12).expand(2, -1))
    truth.valid[1, 11] = False
    errors = completion_errors(torch.full((2, 1, 12, 30), 0.5), truth)[:, 0] * 1000
    pixels = views.reshape(2, 12, 30).astype(np.float64) / 255
    by_hand = [((pixels[0] - 0.5) ** 2).mean() * 1000, ((pixels[1, :11] - 0.5) ** 2).mean() * 1000]
    assert errors.tolist() == pytest.approx(by_hand, rel=1e-6)


def test_feature_targets_are_the_standardised_projected_views_as_before(tmp_path):
    """A file without thumbnails (the default target) trains a feature decoder whose targets are the
    hand-computed recipe; a checkpoint from before the target was recorded loads as that decoder."""
    rng = np.random.default_rng(2)
    feats = rng.normal(size=(30, 3, 4, 6)) * rng.uniform(0.5, 3.0, size=6) + rng.normal(size=6)
    data = _write(tmp_path / "plain.h5", feats, None, GRID)
    out = tmp_path / "features"
    run_cli("train", data, "--method", "look-around-random", "--out", out, "--quiet", *_sets(*QUICK, "target_dim=3"))
    model = load_model(RunDir(out))
    assert (model.spec.target, model.spec.view_dim) == ("features", 3)
    grid = open_viewgrid(data)
    train, test = grid.load_split("train"), grid.load_split("test")
    seen = train.feats.astype(np.float64).reshape(-1, 6)
    mean, std = seen.mean(axis=0), seen.std(axis=0)
    values, vectors = np.linalg.eigh(np.cov(((seen - mean) / std).T, bias=True))
    basis = vectors[:, ::-1][:, :3]
    basis *= np.where(basis.sum(axis=0) < 0, -1.0, 1.0)
    norm = values[::-1][:3].mean() ** -0.5
    by_hand = ((test.feats.astype(np.float64).reshape(-1, 6) - mean) / std) @ basis * norm
    targets = grid_targets(model.decoder, ViewGridEnv(test, grid.meta))
    assert targets.reshape(-1, 3).numpy() == pytest.approx(by_hand, abs=1e-4)
    # an old checkpoint: its spec has no target, and it means features
    checkpoint = RunDir(out).load_checkpoint("best")
    old = {key: value for key, value in checkpoint["spec"].items() if key != "target"}
    before = ActiveRecognizer(ModelSpec(**old))
    before.load_state_dict(checkpoint["model"])
    assert torch.equal(grid_targets(before.decoder, ViewGridEnv(test, grid.meta)), targets)


# ---------------------------------------------------------------------------------- end to end


def test_auto_completes_the_pixels_of_a_file_with_thumbnails_and_eval_scores_them(toy):
    data, run = toy
    model = load_model(RunDir(run))
    assert (model.spec.target, model.spec.view_dim, model.decoder.view_dim) == ("pixels", 8 * 10 * 3, 240)
    table = run_cli("eval", run, "--steps", "1,3", "--quiet").output
    assert table.startswith("**Look-around: completion error (MSE x 1000, lower is better)**")
    record = json.loads((run / "eval.json").read_text())
    assert record["task"] == "completion" and 0 < record["per_step"][-1] < 1000
    # the agent scores each split on its own thumbnails (val and test share their ids)
    grid, agent = open_viewgrid(data), get_method("look-around-random").load_agent(RunDir(run))
    for split in ("val", "test"):
        env = ViewGridEnv(grid.load_split(split), grid.meta)
        views = grid.load_split(split, with_views=True).views
        assert torch.equal(agent.targets(env), torch.from_numpy(views).float().reshape(3, 12, 240) / 255)


def test_a_pixel_run_whose_data_file_moved_is_scored_on_the_thumbnails_of_the_file_given(toy, tmp_path):
    data, run = toy
    scored = tmp_path / "scored"
    shutil.copytree(run, scored)
    (scored / "eval.json").unlink(missing_ok=True)
    run_cli("eval", scored, "--quiet")
    expected = json.loads((scored / "eval.json").read_text())["per_step"]
    moved = tmp_path / "moved.h5"
    shutil.move(shutil.copy(data, tmp_path / "copy.h5"), moved)
    config = json.loads((scored / "config.json").read_text())
    (scored / "config.json").write_text(json.dumps({**config, "data": str(tmp_path / "copy.h5")}))
    (scored / "eval.json").unlink()
    run_cli("eval", scored, "--data", moved, "--quiet")
    assert json.loads((scored / "eval.json").read_text())["per_step"] == expected


def test_the_decoder_completes_the_pixels_of_a_grid_it_memorised(one_scene, tmp_path):
    """One scene seen over and over: after training its pixels are the truth at t = T, in the
    episode's frame (the decoder's own completion, nothing pasted)."""
    out = tmp_path / "run"
    pairs = (
        "max_epochs=20",
        "patience=20",
        "hidden=64",
        "motion_dim=8",
        "lr=0.01",
        "batch_size=8",
        "min_epoch_episodes=256",
        "target=pixels",
    )
    run_cli("train", one_scene, "--method", "look-around-random", "--T", "2", "--out", out, "--quiet", *_sets(*pairs))
    model = load_model(RunDir(out))
    assert (model.spec.target, model.spec.view_dim) == ("pixels", 48)
    grid = open_viewgrid(one_scene)
    test = grid.load_split("test", with_views=True)
    env = ViewGridEnv(test, grid.meta)
    targets = grid_targets(model.decoder, env, test.views)
    instances = torch.arange(env.n_instances).repeat_interleave(12)
    starts = torch.cartesian_prod(torch.arange(3), torch.arange(4)).repeat(env.n_instances, 1)
    with torch.no_grad():
        traj = model.rollout(env, instances, starts, 2, True, torch.Generator().manual_seed(0))
        errors = completion_errors(model.complete(traj), episode_truth(env, targets, instances, starts))
    mean_view = float(targets.var(dim=1, unbiased=False).mean())  # the error of the scene's mean view
    assert float(errors[:, -1].max()) < 0.05 * mean_view, (float(errors[:, -1].max()), mean_view)


def test_target_pixels_on_a_file_without_thumbnails_is_one_line_before_training(tmp_path):
    data = toy_grid(tmp_path / "plain.h5")
    out = tmp_path / "run"
    result = run_cli(
        "train", data, "--method", "look-around", "--out", out, "--quiet", *_sets(*QUICK, "target=pixels"), expect=2
    )
    assert result.output.strip().splitlines() == [
        f"Error: {data}: stores no view thumbnails, which target=pixels completes (prepare it with --thumbnails,"
        " or use target=features)"
    ]
    assert not list(out.glob("*.pt")) and not (out / "metrics.jsonl").exists()


def test_lar_show_draws_the_completed_grid_beside_the_truth(toy, tmp_path):
    data, run = toy
    episodes = chosen_views(run, instances=2)
    assert episodes.completed is not None and episodes.truth_grid is not None
    assert episodes.completed.shape == episodes.truth_grid.shape == (2, 3, 4, 8, 10, 3)
    test = open_viewgrid(data).load_split("test", with_views=True).views
    assert np.array_equal(episodes.truth_grid, test[episodes.instances])
    for r, path in enumerate(episodes.poses):  # the views seen are pasted in, in the grid's own cells
        for e, a in path:
            assert np.array_equal(episodes.completed[r, e, a], episodes.truth_grid[r, e, a])
        unseen = [(e, a) for e in range(3) for a in range(4) if [e, a] not in path.tolist()]
        assert any(not np.array_equal(episodes.completed[r, e, a], episodes.truth_grid[r, e, a]) for e, a in unseen)
    features = tmp_path / "features"
    run_cli("train", data, "--method", "look-around-random", "--out", features, "--quiet",
            *_sets(*QUICK, "target=features"))  # fmt: skip
    assert chosen_views(features, instances=2).completed is None  # features cannot be drawn
    pictures = {}
    for name, source in (("pixels", run), ("features", features)):
        pictures[name] = tmp_path / f"{name}.png"
        assert run_cli("show", source, "--instances", "2", "--out", pictures[name]).output.strip().startswith("wrote")
    (wide, high), (narrow, same) = (Image.open(pictures[n]).size for n in ("pixels", "features"))
    assert high == same and wide > narrow + 300  # two more panels a row: completed and truth
