"""The look-around task (docs/lookaround.md): completing the view grid, its controls, its
table, and the transfer of its policy to recognition."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lar_cli.app import train_run
from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.tables import build_table, render_tables
from lar_cli.models.parts import Decoder
from lar_cli.training.completion import (
    Truth,
    completion_errors,
    episode_frame,
    episode_truth,
    leave_one_out_mean,
    pasted,
    seen_views,
    view_bonus,
)
from lar_cli.training.completion_targets import fit_targets, grid_targets
from lar_cli.training.loop import load_model
from lar_cli.training.sidekick import view_informativeness
from tests._train_data import one_row_scenes, one_scene
from tests.conftest import run_cli, watch_test_split

# Enough for the decoder to learn the one-row scenes (32 Adam steps an epoch) in ~15 s a run.
LEARN = (
    "max_epochs=12",
    "hidden=64",
    "motion_dim=8",
    "val_starts=4",
    "min_epoch_episodes=1024",
    "lr=0.01",
    "batch_size=32",
)


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    return one_row_scenes(tmp_path_factory.mktemp("scenes"))


@pytest.fixture(scope="module")
def memorised(tmp_path_factory):
    return one_scene(tmp_path_factory.mktemp("one"))


# ------------------------------------------------------------------------------------ units


def test_the_frame_counts_azimuths_from_the_first_view(memorised):
    grid = open_viewgrid(memorised)
    env = ViewGridEnv(grid.load_split("train"), grid.meta)
    frame = episode_frame(env, torch.tensor([[1, 2], [0, 0]]))
    # 3 x 4, azimuth wraps and is unknown: column j of the frame is azimuth start + j
    assert frame[0].view(3, 4).tolist() == [[2, 3, 0, 1], [6, 7, 4, 5], [10, 11, 8, 9]]
    assert frame[1].tolist() == list(range(12))


def test_seen_views_are_pasted_and_missing_views_do_not_count():
    frame = torch.tensor([[0, 1, 2]])
    seen = seen_views(torch.tensor([[1, 1, 2]]), frame)
    assert seen[0].tolist() == [[False, True, False], [False, True, False], [False, True, True]]
    truth = Truth(torch.ones((1, 3, 2)), torch.tensor([[True, True, False]]), frame)
    completion = torch.zeros((1, 3, 3, 2))
    errors = completion_errors(pasted(completion, truth, seen), truth)
    assert errors[0].tolist() == pytest.approx([0.5, 0.5, 0.5])  # view 2 is missing: only 0 and 1 count


def test_targets_have_unit_mean_square_on_the_training_views(memorised):
    grid = open_viewgrid(memorised)
    train = grid.load_split("train")
    decoder = Decoder(8, 1, 12, 4, grid.meta.feature_dim)
    fit_targets(decoder, train)
    targets = grid_targets(decoder, ViewGridEnv(train, grid.meta))
    assert targets.shape == (len(train), 12, 4)
    assert float(targets.pow(2).mean()) == pytest.approx(1.0, rel=1e-3)


def test_the_baseline_of_each_episode_is_the_mean_of_the_others():
    gains = torch.tensor([[1.0], [2.0], [6.0]])
    assert leave_one_out_mean(gains)[:, 0].tolist() == [4.0, 3.5, 1.5]


def test_a_decoded_sample_of_views_is_the_whole_grids_decoding_at_those_views():
    torch.manual_seed(0)
    decoder = Decoder(hidden=8, proprio_dim=1, n_views=12, view_dim=3, feature_dim=5, width=16)
    a, proprio, views = torch.randn(2, 3, 8), torch.randn(2, 3, 1), torch.tensor([4, 0, 11])
    assert torch.allclose(decoder(a, proprio, views), decoder(a, proprio)[:, :, views], atol=1e-6)


def test_the_error_of_a_sample_of_views_estimates_the_whole_grids_without_bias():
    """A batch that decodes ``decoded_views`` of the grid scores an unbiased estimate of the
    whole grid's error (each draw alone is not the whole grid's)."""
    torch.manual_seed(0)
    completion = torch.randn(2, 3, 12, 4)
    truth = Truth(torch.randn(2, 12, 4), None, torch.arange(12).expand(2, -1))
    whole = completion_errors(completion, truth)
    draws = [torch.randperm(12)[:4] for _ in range(4000)]
    errors = [completion_errors(completion[:, :, views], truth.of_views(views)) for views in draws]
    assert torch.allclose(torch.stack(errors).mean(dim=0), whole, rtol=0.02)
    assert not torch.allclose(errors[0], whole, rtol=0.02)


# ------------------------------------------------------------------------------- end to end


def test_the_decoder_completes_a_grid_it_memorised(memorised, tmp_path):
    """One scene seen over and over: after training, its completion equals the truth, in the
    episode's frame, from the first view on (the first view tells which way round it is)."""
    out = tmp_path / "run"
    pairs = (
        "max_epochs=40",
        "patience=40",
        "hidden=64",
        "motion_dim=8",
        "lr=0.01",
        "batch_size=8",
        "min_epoch_episodes=256",
    )
    run_cli("train", memorised, "--method", "look-around-random", "--T", "2", "--out", out, "--quiet", *_sets(*pairs))
    model = load_model(RunDir(out))
    grid = open_viewgrid(memorised)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    targets = grid_targets(model.decoder, env)
    instances = torch.arange(env.n_instances).repeat_interleave(12)
    starts = torch.cartesian_prod(torch.arange(3), torch.arange(4)).repeat(env.n_instances, 1)
    with torch.no_grad():
        traj = model.rollout(env, instances, starts, 2, True, torch.Generator().manual_seed(0))
        errors = completion_errors(model.complete(traj), episode_truth(env, targets, instances, starts))
    assert float(errors.max()) < 0.02, "not even pasting: the decoder's own completion is the truth"


@pytest.mark.slow
def test_the_learned_policy_completes_better_than_random_and_large_moves(scenes, tmp_path):
    """Where one row tells the whole scene, the learned policy finds it: lower error at T than
    random moves and the large-move rule, on the test split, for each of two seeds."""
    errors: dict[str, list[float]] = {}
    for method in ("look-around", "look-around-random", "look-around-large-moves"):
        for seed in (0, 1):
            out = tmp_path / f"{method}-{seed}"
            run_cli("train", scenes, "--method", method, "--seed", seed, "--out", out, "--quiet", *_sets(*LEARN))
            run_cli("eval", out, "--steps", "1,2", "--quiet")
            errors.setdefault(method, []).append(json.loads((out / "eval.json").read_text())["per_step"][-1])
    learned, random, large = (
        np.array(errors[m]) for m in ("look-around", "look-around-random", "look-around-large-moves")
    )
    assert (learned < large - 10).all() and (learned < random - 40).all(), errors
    assert all(
        e[1] <= e[0]
        for e in (
            json.loads((tmp_path / f"look-around-random-{s}" / "eval.json").read_text())["per_step"] for s in (0, 1)
        )
    )


def test_the_best_open_loop_control_moves_every_start_row_to_the_row_that_tells_the_scene(scenes, tmp_path):
    """The scene is told by row 0, one move away from every row: the table chosen on validation
    takes that move from every start elevation, and completes better than random moves."""
    errors = {}
    for method in ("look-around-best-open-loop", "look-around-random"):
        out = tmp_path / method
        run_cli("train", scenes, "--method", method, "--T", "2", "--out", out, "--quiet", *_sets(*LEARN))
        run_cli("eval", out, "--quiet")
        errors[method] = json.loads((out / "eval.json").read_text())["per_step"][-1]
    model = load_model(RunDir(tmp_path / "look-around-best-open-loop"))
    grid = open_viewgrid(scenes)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    starts = torch.stack([torch.arange(env.n_elev), torch.zeros(env.n_elev, dtype=torch.long)], dim=1)
    first = model.open_loop[env.proprio_index_cells(env.cell(starts)), 0]
    assert env.pose(env.move_cells(env.cell(starts), first))[1:, 0].tolist() == [0] * (env.n_elev - 1)
    assert errors["look-around-best-open-loop"] < errors["look-around-random"] - 40, errors


def test_random_moves_complete_better_with_every_step(scenes, tmp_path):
    out = tmp_path / "run"
    pairs = [p for p in LEARN if not p.startswith("max_epochs")] + ["max_epochs=4"]
    run_cli("train", scenes, "--method", "look-around-random", "--T", "4", "--out", out, "--quiet", *_sets(*pairs))
    table = run_cli("eval", out, "--steps", "1,2,3,4", "--quiet").output
    per_step = json.loads((out / "eval.json").read_text())["per_step"]
    assert all(later < earlier for earlier, later in zip(per_step, per_step[1:])), per_step
    assert table.startswith("**Look-around: completion error (MSE x 1000, lower is better)**")


def test_a_frozen_transferred_policy_is_the_look_around_runs_bit_for_bit(scenes, tmp_path):
    look = tmp_path / "look"
    quick = ("max_epochs=2", "hidden=16", "motion_dim=4", "val_starts=2", "min_epoch_episodes=256")
    run_cli("train", scenes, "--method", "look-around", "--out", look, "--quiet", *_sets(*quick))
    moved = tmp_path / "transfer"
    run_cli(
        "train",
        scenes,
        "--method",
        "transferred-look-around",
        "--policy-from",
        look,
        "--out",
        moved,
        "--quiet",
        *_sets(*quick),
    )
    guide = RunDir(look).load_checkpoint("best")["model"]
    for name in ("best", "last"):
        state = RunDir(moved).load_checkpoint(name)["model"]
        assert all(torch.equal(state[f"guide.{key}"], value) for key, value in guide.items())
    # the moves it takes are the look-around model's own greedy moves
    grid = open_viewgrid(scenes)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    instances, starts = torch.arange(env.n_instances), torch.zeros((env.n_instances, 2), dtype=torch.long)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        theirs = load_model(RunDir(look)).rollout(env, instances, starts, 2, True, generator).moves
        ours = load_model(RunDir(moved)).rollout(env, instances, starts, 2, True, generator).moves
    assert torch.equal(theirs, ours)
    table = run_cli("eval", moved, look, "--quiet").output
    assert "Look-around policy (transferred)" in table and "**Look-around: completion error" in table


def test_a_fine_tuned_recogniser_starts_as_the_look_around_model(scenes, tmp_path):
    """At learning rate 0 no weight moves (batch-norm statistics do), so the fine-tuned run's
    weights are where it started."""
    look = tmp_path / "look"
    quick = ("max_epochs=1", "hidden=16", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64")
    run_cli("train", scenes, "--method", "look-around", "--out", look, "--quiet", *_sets(*quick))
    tuned = tmp_path / "tuned"
    run_cli(
        "train", scenes, "--method", "fine-tuned-look-around", "--policy-from", look, "--out", tuned, "--quiet",
        *_sets(*quick, "lr=0"),
    )  # fmt: skip
    theirs, ours = (RunDir(run).load_checkpoint("best")["model"] for run in (look, tuned))
    shared = [key for key in theirs if key.split(".")[0] in ("sensor", "aggregator", "actor") and "running_" not in key]
    assert shared and all(torch.equal(ours[key], theirs[key]) for key in shared)
    assert any(key.startswith("classifier.") for key in ours) and not any(key.startswith("guide.") for key in ours)
    other = tmp_path / "other"
    result = run_cli(
        "train", scenes, "--method", "fine-tuned-look-around", "--policy-from", look, "--out", other,
        *_sets(*quick, "hidden=8"), expect=2,
    )  # fmt: skip
    assert result.output.strip().splitlines()[-1].startswith(f"Error: {look}: its sensor does not fit this run's")


def test_the_critic_predicts_the_error_a_choice_removes_better_than_a_constant(scenes, tmp_path):
    """With baseline=critic the trained CRITIC explains part of the spread of the error its
    policy's choices remove (a constant baseline, the batch's mean, explains none of it)."""
    out = tmp_path / "critic"
    pairs = [p for p in LEARN if not p.startswith("max_epochs")] + ["max_epochs=6", "baseline=critic"]
    run_cli("train", scenes, "--method", "look-around", "--T", "3", "--out", out, "--quiet", *_sets(*pairs))
    model = load_model(RunDir(out))
    grid = open_viewgrid(scenes)
    env = ViewGridEnv(grid.load_split("train"), grid.meta)
    generator = torch.Generator().manual_seed(1)
    instances = torch.arange(env.n_instances).repeat(8)
    starts = env.random_starts(instances, generator)
    with torch.no_grad():
        traj = model.rollout(env, instances, starts, 3, False, generator)
        errors = completion_errors(
            model.complete(traj), episode_truth(env, grid_targets(model.decoder, env), instances, starts)
        )
        gains = errors[:, :-1] - errors[:, -1:]
        values = model.critic(traj.aggregates[:, :-1], traj.proprio[:, :-1])
    assert (values - gains).pow(2).mean() < 0.95 * gains.var(dim=0).mean()


def test_the_reward_sidekick_scores_the_views_that_tell_the_scene_highest(scenes, tmp_path):
    """A one-view run scores row 0 (whose views show the whole scene) above every other row, and
    a look-around run trained with it logs a bonus weight that falls to 0."""
    one = tmp_path / "one"
    run_cli("train", scenes, "--method", "look-around-one-view", "--out", one, "--quiet", *_sets(*LEARN))
    grid = open_viewgrid(scenes)
    env = ViewGridEnv(grid.load_split("train"), grid.meta)
    scores = view_informativeness(load_model(RunDir(one)), env).view(env.n_instances, env.n_elev, env.n_azim)
    per_row = scores.mean(dim=(0, 2))
    assert per_row[0] > per_row[1:].max() and per_row[0] > 0, per_row
    out = tmp_path / "kick"
    quick = ("max_epochs=3", "hidden=16", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64")
    run_cli(
        "train", scenes, "--method", "look-around", "--out", out, "--quiet",
        *_sets(*quick, f"sidekick_from={one}", "sidekick_epochs=2"),
    )  # fmt: skip
    weights = [json.loads(line)["sidekick_weight"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert weights == [1.0, 0.5, 0.0]
    result = run_cli(
        "train", scenes, "--method", "look-around", "--out", tmp_path / "bad", *_sets(*quick, f"sidekick_from={out}"),
        expect=2,
    )  # fmt: skip
    assert result.output.strip().splitlines()[-1] == (
        f"Error: {out}: is a 'look-around' run; sidekick_from takes a look-around-one-view run"
    )


def test_the_sidekick_bonus_counts_each_view_once():
    """A view seen again earns nothing; the bonus of views 2..T is read at their cells."""

    class Grid:
        n_azim = 3

        def cell(self, poses):
            return poses[..., 0] * 3 + poses[..., 1]

    informativeness = torch.arange(6.0).view(1, 6)  # scene 0: cell c scores c
    poses = torch.tensor([[[0, 1], [1, 2], [0, 1], [1, 2], [1, 0]]])  # cells 1, 5, 1, 5, 3
    bonus = view_bonus(informativeness, Grid(), torch.tensor([0]), poses)
    assert bonus.tolist() == [[5.0, 0.0, 0.0, 3.0]]


def test_a_policy_from_a_run_that_is_not_look_around_is_one_line(scenes, tmp_path):
    other = tmp_path / "other"
    run_cli(
        "train", scenes, "--method", "look-around-random", "--out", other, "--quiet", *_sets("max_epochs=1", "hidden=8")
    )
    result = run_cli(
        "train",
        scenes,
        "--method",
        "transferred-look-around",
        "--policy-from",
        other,
        "--out",
        tmp_path / "t",
        expect=2,
    )
    assert result.output.strip().splitlines()[-1] == (
        f"Error: {other}: is a 'look-around-random' run; --policy-from takes a look-around run"
    )


def test_nothing_that_chooses_reads_the_test_split(scenes, tmp_path, monkeypatch):
    """Training a look-around policy (with its demo sidekick) and a recogniser on its policy
    reads train and validation only."""
    touched = watch_test_split(monkeypatch)
    quick = ("max_epochs=1", "hidden=8", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64")
    look = train_run(scenes, "look-around", tmp_path / "look", overrides=(*quick, "teacher=1"), quiet=True)
    train_run(
        scenes, "transferred-look-around", tmp_path / "t", overrides=(*quick, f"policy_from={look.path}"), quiet=True
    )
    assert touched == []
    open_viewgrid(scenes)  # the instrument works: a full open checks the test split
    assert touched


def test_the_completion_table_bolds_the_lowest_error():
    def record(method, label, value):
        return {
            "task": "completion",
            "method": method,
            "label": label,
            "group": "lookaround",
            "dataset": "d",
            "data_sha256": "a" * 64,
            "data_file": "d.h5",
            "seed": 0,
            "T": 1,
            "per_step": [value],
            "run": f"r/{method}",
        }

    records = [record("look-around-random", "Random moves", 300.0), record("look-around", "Learned", 200.0)]
    table = build_table(records, steps=(1,))
    assert table.best == {(1, 0)}
    text = render_tables(records, (1,), "md")
    assert "| **200.00** |" in text and "| 300.00 |" in text


def test_lar_show_draws_a_look_around_runs_glimpses_with_the_error_each_leaves(tmp_path):
    from lar_cli.evaluation.pictures import chosen_views
    from tests.evalkit import toy_grid

    data = toy_grid(tmp_path / "toy.h5", with_views=True)
    out = tmp_path / "run"
    quick = ("max_epochs=2", "hidden=8", "motion_dim=4", "val_starts=2", "min_epoch_episodes=64", "batch_size=4")
    run_cli("train", data, "--method", "look-around-random", "--out", out, "--quiet", *_sets(*quick))
    episodes = chosen_views(out, instances=2)
    assert [len(row) for row in episodes.beliefs] == [3, 3]  # the file's T = 3
    assert all(b.startswith("error ") and float(b.split()[1]) >= 0 for row in episodes.beliefs for b in row)
    assert run_cli("show", out, "--out", tmp_path / "v.png").output.strip() == f"wrote {tmp_path / 'v.png'}"


def test_peek_saliency_moves_to_the_most_salient_unseen_view_in_reach(memorised):
    from lar_cli.models.walks import PeekSaliency

    grid = open_viewgrid(memorised)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    walk = PeekSaliency(torch.zeros(env.feature_dim), torch.ones(env.feature_dim))
    instances, cells = torch.tensor([0]), torch.tensor([5])  # elevation 1, azimuth 1
    salient = walk.saliency(env, instances)[0]
    moves = walk(env, instances, cells, 4, torch.Generator())[0]
    visited = [5]
    for move in moves.tolist():
        visited.append(int(env.move_cells(torch.tensor(visited[-1]), torch.tensor(move))))
    reach = env.move_cells(torch.tensor(5), torch.arange(env.n_moves)).tolist()
    assert visited[1] == max((c for c in reach if c != 5), key=lambda c: float(salient[c]))
    assert len(set(visited)) == len(visited), "it never looks twice while unseen views are in reach"
