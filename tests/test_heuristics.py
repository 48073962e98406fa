"""The content-blind controls: large moves and the best open-loop table (the Heuristic rows)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from lar_cli.core.runs import RunDir
from lar_cli.data.motions import axis_motions, block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGrid, ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.evaluate import evaluate_run, load_test
from lar_cli.evaluation.pictures import chosen_views
from lar_cli.methods import get_method
from lar_cli.models import ActiveRecognizer, ModelSpec, answer
from lar_cli.models.walks import OpenLoop, large_moves, nearest_allowed
from lar_cli.training.completion import completion_error_per_step, completion_judge
from lar_cli.training.completion_targets import grid_targets
from lar_cli.training.open_loop import best_of, choose_open_loop, searches_after
from tests._train_data import BUDGET, FAST, FAST_OPTIONS, one_row_benchmark, tiny_benchmark
from tests.conftest import run_cli
from tests.evalkit import toy_grid


def grid_env(
    shape: tuple[int, int],
    motions: np.ndarray,
    wrap: tuple[bool, bool],
    valid: np.ndarray | None = None,
    proprio: str = "elevation",
    n: int = 2,
) -> ViewGridEnv:
    """An environment of ``n`` instances with blank 4-d views; only its geometry matters here."""
    n_elev, n_azim = shape
    split = SplitData(np.zeros((n, n_elev, n_azim, 4), np.float16), np.arange(n) % 2, [str(i) for i in range(n)], valid)
    grid = GridSpec(tuple(range(n_elev)), tuple(range(n_azim)), *wrap)
    meta = ViewGridMeta("toy", grid, ["a", "b"], 4, motions, default_T=3, proprio_axis=proprio)
    return ViewGridEnv(split, meta)


def walk_poses(env: ViewGridEnv, walk, starts: list[tuple[int, int]], T: int, instances=None) -> list[list[tuple]]:
    """The poses visited by ``walk`` from ``starts``, one list per episode."""
    inst = torch.zeros(len(starts), dtype=torch.long) if instances is None else torch.as_tensor(instances)
    cells = env.cell(torch.as_tensor(starts))
    moves = walk(env, inst, cells, T, torch.Generator().manual_seed(0))
    path = [cells]
    for t in range(T - 1):
        path.append(env.move_cells(path[-1], moves[:, t]))
    return [[tuple(p) for p in env.pose(torch.stack(path, dim=1))[b].tolist()] for b in range(len(starts))]


def test_displacements_are_what_a_move_really_does_at_edges_and_round_the_wrap():
    env = grid_env((4, 8), np.array([[2, 3], [-2, -3], [0, 7], [0, -4], [0, 4]]), (False, True))
    top, bottom = env.cell(torch.tensor([3, 0])), env.cell(torch.tensor([0, 0]))
    assert env.displacements[top].tolist() == [[0, 3], [-2, -3], [0, -1], [0, -4], [0, 4]]
    assert env.displacements[bottom].tolist() == [[2, 3], [0, -3], [0, -1], [0, -4], [0, 4]]


def test_large_moves_take_the_largest_move_and_bounce_off_clamped_edges():
    """SUN360's 5 x 7 block on a clamped-elevation, wrapped-azimuth grid: +2/+3 to the top, then
    -2/+3 (the heading turns where the edge cuts the move short) and, from row 1, +2 again (-2
    would be cut to -1: size comes before heading); azimuth keeps turning right."""
    env = grid_env((6, 12), block_motions(2, 3), (False, True))
    (path,) = walk_poses(env, large_moves, [(1, 0)], 6)
    assert path == [(1, 0), (3, 3), (5, 6), (3, 9), (1, 0), (3, 3)]
    # every move taken is one of the largest the grid allows where it is taken
    sizes = (env.displacements.float() ** 2).sum(-1)
    for here, there in zip(path, path[1:], strict=False):
        made = np.subtract(there, here)
        made[1] = (made[1] + 6) % 12 - 6
        assert (made**2).sum() == sizes[env.cell(torch.tensor(here))].max()


def test_the_heading_keeps_large_moves_on_a_clamped_turntable_from_rocking_between_two_views():
    """A fixed sign would go 5, 8, 5, 8, ...: at 5 the heading (left, since the edge at 8 sent
    it back) breaks the tie between +3 and -3."""
    env = grid_env((1, 10), axis_motions(3), (False, False), proprio="azimuth")
    (path,) = walk_poses(env, large_moves, [(0, 5)], 6)
    assert [a for _, a in path] == [5, 8, 5, 2, 5, 8]


def test_large_moves_take_the_largest_allowed_move_on_a_masked_grid():
    valid = np.ones((1, 1, 10), bool)
    valid[0, 0, 3] = False  # +3 from 0 lands on a missing view
    env = grid_env((1, 10), axis_motions(3), (False, False), valid=valid, proprio="azimuth", n=1)
    (path,) = walk_poses(env, large_moves, [(0, 0)], 3)
    assert path == [(0, 0), (0, 2), (0, 5)]


def test_open_loop_moves_depend_only_on_the_start_proprioception_and_the_step():
    env = grid_env((3, 6), block_motions(1, 1), (False, True), n=3)
    table = torch.tensor([[5, 7], [1, 4], [2, 8]])  # move indices per start elevation and step
    starts = [(0, 0), (0, 4), (1, 2), (1, 5), (2, 1)]
    inst = torch.tensor([0, 2, 1, 0, 2])
    moves = OpenLoop(table)(env, inst, env.cell(torch.as_tensor(starts)), 3, torch.Generator())
    assert moves.tolist() == [[5, 7], [5, 7], [1, 4], [1, 4], [2, 8]]
    longer = OpenLoop(table)(env, inst[:1], env.cell(torch.tensor([[0, 0]])), 5, torch.Generator())
    assert longer.tolist() == [[5, 7, 7, 7]]  # beyond the table: its last column again


def test_an_open_loop_move_that_is_not_allowed_becomes_the_nearest_allowed_one():
    valid = np.ones((1, 1, 10), bool)
    valid[0, 0, 3] = False
    env = grid_env((1, 10), axis_motions(3), (False, False), valid=valid, proprio="azimuth", n=1)
    plus3, plus2 = 6, 5  # axis_motions(3): d_azim -3..3
    table = torch.full((10, 1), plus3)
    moves = OpenLoop(table)(env, torch.tensor([0, 0]), env.cell(torch.tensor([[0, 0], [0, 1]])), 2, torch.Generator())
    assert moves[:, 0].tolist() == [plus2, plus3]  # from 0, +3 is missing: +2; from 1, +3 exists


def test_an_allowed_move_stays_itself_where_an_earlier_move_does_the_same_at_a_clamped_edge():
    valid = np.ones((1, 1, 10), bool)
    valid[0, 0, 5] = False  # a mask makes moves go through nearest_allowed at all
    env = grid_env((1, 10), axis_motions(3), (False, False), valid=valid, proprio="azimuth", n=1)
    at_zero = env.cell(torch.tensor([[0, 0]])).repeat(4)
    minus3, minus1, stay, plus1 = 0, 2, 3, 4  # from azimuth 0, -3..-1 all do what staying does
    wanted = torch.tensor([minus3, minus1, stay, plus1])
    assert nearest_allowed(env, torch.zeros(4, dtype=torch.long), at_zero, wanted).tolist() == wanted.tolist()


def test_the_best_move_is_the_most_correct_then_the_most_likely_then_the_first():
    correct = torch.tensor([[3.0, 1.0, 0.0], [3.0, 2.0, 0.0], [1.0, 2.0, 0.0]])
    loglik = torch.tensor([[-5.0, -1.0, -2.0], [-4.0, -3.0, -2.0], [-1.0, -2.0, -2.0]])
    assert best_of(correct, loglik).tolist() == [1, 2, 0]


def test_searches_double_their_interval():
    assert [e for e in range(1, 40) if searches_after(e)] == [1, 2, 4, 8, 16, 32]


def test_the_greedy_search_picks_per_start_row_the_move_onto_the_informative_row():
    """A planted model: its classifier reads the view's first two features (the class, on row
    0 only), so the best move before view 2 from elevation e is the one that lands on row 0."""
    n_elev, n = 3, 8
    feats = np.zeros((n, n_elev, 2, 2), np.float32)
    labels = np.arange(n) % 2
    feats[np.arange(n), 0, :, labels] = 5.0  # row 0 shows the class
    split = SplitData(feats.astype(np.float16), labels, [str(i) for i in range(n)])
    grid = GridSpec(tuple(range(n_elev)), (0, 1), False, True)
    meta = ViewGridMeta("toy", grid, ["a", "b"], 2, block_motions(2, 0), default_T=2)  # d_elev -2..2
    env = ViewGridEnv(split, meta)
    spec = ModelSpec(2, env.n_moves, 2, 0, 2, hidden=2, motion_dim=0, cell="rnn", policy="open-loop", open_loop_bins=3)
    model = ActiveRecognizer(spec).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        model.sensor.view.weight.copy_(torch.eye(2))
        model.sensor.fuse.weight.copy_(torch.eye(2))
        model.sensor.norm.weight.fill_(1.0)  # type: ignore[union-attr]
        model.aggregator.recur.weight.copy_(torch.eye(2))
        model.classifier.norm_weight.fill_(1.0)
        model.classifier.weight.copy_(torch.eye(2).expand(2, 2, 2))
    instances = torch.arange(n).repeat(3)
    starts = torch.stack([torch.arange(3).repeat_interleave(n), torch.zeros(3 * n, dtype=torch.long)], dim=1)
    table = choose_open_loop(model, env, instances, starts, 2)
    landing = [int(env.pose(env.move_cells(env.cell(torch.tensor([e, 0])), table[e, 0]))[0]) for e in range(3)]
    assert landing == [0, 0, 0] and torch.equal(model.open_loop, table)


def random_view_env(cell: str = "rnn", masked: bool = True, n: int = 6) -> tuple[ViewGridEnv, ActiveRecognizer]:
    """A 4 x 6 grid of random 5-d views, a few of them missing, and an untrained open-loop model on it."""
    rng = np.random.default_rng(3)
    valid = rng.random((n, 4, 6)) > 0.2 if masked else None
    if valid is not None:
        valid[:, :, 0] = True  # every scene keeps its azimuth-0 column, where the episodes start
    split = SplitData(
        rng.normal(size=(n, 4, 6, 5)).astype(np.float16), np.arange(n) % 3, [str(i) for i in range(n)], valid
    )
    meta = ViewGridMeta(
        "toy",
        GridSpec((0, 1, 2, 3), tuple(range(6)), False, True),
        ["a", "b", "c"],
        5,
        block_motions(1, 2),
        default_T=4,
    )
    env = ViewGridEnv(split, meta)
    torch.manual_seed(0)
    spec = ModelSpec(5, env.n_moves, 3, 0, 4, hidden=8, motion_dim=3, cell=cell, policy="open-loop", open_loop_bins=4)
    model = ActiveRecognizer(spec)
    with torch.no_grad():  # non-trivial running statistics, as after training
        model.classifier.running_mean.normal_()
        model.sensor.norm.running_var.uniform_(0.5, 2.0)  # type: ignore[union-attr]
    return env, model


def episodes_from_column_zero(env: ViewGridEnv) -> tuple[torch.Tensor, torch.Tensor]:
    """Every instance from every elevation at azimuth 0."""
    instances = torch.arange(env.n_instances).repeat(4)
    starts = torch.stack(
        [torch.arange(4).repeat_interleave(env.n_instances), torch.zeros(4 * env.n_instances, dtype=torch.long)], 1
    )
    return instances, starts


@pytest.mark.parametrize("cell, masked", [("rnn", True), ("lstm", True), ("rnn", False)])
def test_branching_scores_every_last_move_as_a_rollout_that_takes_it(cell, masked):
    env, model = random_view_env(cell, masked)
    model.train()  # branch reads the model in evaluation mode whatever its mode, and leaves that mode
    instances, starts = episodes_from_column_zero(env)
    table = torch.randint(0, env.n_moves, (4, 3), generator=torch.Generator().manual_seed(2))
    scores = torch.log_softmax(model.branch(env, instances, starts, 3, OpenLoop(table)), dim=2)
    assert model.training and scores.shape == (len(instances), env.n_moves, 3)
    for move in range(env.n_moves):
        candidate = table.clone()
        candidate[:, 1] = move
        rolled, _, _ = answer(model, env, instances, starts, 3, True, torch.Generator(), "step", OpenLoop(candidate))
        torch.testing.assert_close(scores[:, move], rolled[:, -1])


def rollout_search(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int
) -> torch.Tensor:
    """The greedy open-loop search done the slow way: every candidate move rolled out from the start."""
    table = torch.full_like(model.open_loop, -1)
    bins, labels, n_bins = env.proprio_index_cells(env.cell(starts)), env.labels[instances], table.shape[0]
    seen = torch.bincount(bins, minlength=n_bins) > 0
    for t in range(T - 1):
        correct, loglik = torch.zeros(env.n_moves, n_bins), torch.zeros(env.n_moves, n_bins)
        for move in range(env.n_moves):
            candidate = table.clone()
            candidate[:, t] = move
            log_probs = answer(
                model, env, instances, starts, t + 2, True, torch.Generator(), "step", OpenLoop(candidate)
            )[0][:, -1]
            correct[move] = torch.bincount(bins, (log_probs.argmax(1) == labels).float(), n_bins)
            loglik[move] = torch.bincount(bins, log_probs.gather(1, labels[:, None])[:, 0], n_bins)
        table[:, t] = torch.where(seen, best_of(correct, loglik), -1)
    return table


def test_the_search_chooses_the_table_that_rolling_out_every_candidate_chooses():
    env, model = random_view_env()
    instances, starts = episodes_from_column_zero(env)
    expected = rollout_search(model, env, instances, starts, 4)
    assert torch.equal(choose_open_loop(model, env, instances, starts, 4), expected)
    assert len({tuple(row) for row in expected.tolist()}) > 1  # the start value matters: not a trivial table


def completion_rollout_search(model, env, targets, instances, starts, T):
    """The look-around table chosen by rolling every candidate out from the start and scoring
    its pasted completion error after the candidate's view (what the branched search must equal)."""
    table = torch.full_like(model.open_loop, -1)
    bins, n_bins = env.proprio_index_cells(env.cell(starts)), table.shape[0]
    seen = torch.bincount(bins, minlength=n_bins) > 0
    for t in range(T - 1):
        error = torch.zeros(env.n_moves, n_bins)
        for move in range(env.n_moves):
            candidate = table.clone()
            candidate[:, t] = move
            errors, _ = completion_error_per_step(
                model, env, targets, instances, starts, t + 2, True, torch.Generator(), OpenLoop(candidate)
            )
            error[move] = torch.bincount(bins, errors[:, -1].double(), n_bins).float()
        table[:, t] = torch.where(seen, best_of(-error, -error), -1)
    return table


@pytest.mark.parametrize("masked", [True, False])
def test_the_look_around_search_chooses_what_rolling_out_every_candidate_chooses(masked):
    env, _ = random_view_env(masked=masked)
    torch.manual_seed(0)
    spec = ModelSpec(5, env.n_moves, 0, 1, 4, hidden=8, motion_dim=3, policy="open-loop", open_loop_bins=4)
    model = ActiveRecognizer(replace(spec, n_views=24, view_dim=5, decoder_width=16))
    targets = grid_targets(model.decoder, env)
    instances, starts = episodes_from_column_zero(env)
    expected = completion_rollout_search(model, env, targets, instances, starts, 4)
    judge = completion_judge(model, env, targets)
    assert torch.equal(choose_open_loop(model, env, instances, starts, 4, judge), expected)
    assert len({tuple(row) for row in expected.tolist()}) > 1  # the start value matters: not a trivial table


@pytest.mark.parametrize("policy", ["large-moves", "open-loop"])
def test_a_walking_model_rolls_out_its_own_rule(policy):
    env = grid_env((4, 8), block_motions(2, 3), (False, True), n=2)
    spec = ModelSpec(4, env.n_moves, 2, 0, 3, hidden=8, motion_dim=2, policy=policy, open_loop_bins=4)
    model = ActiveRecognizer(spec).eval()
    if policy == "open-loop":
        model.open_loop.copy_(torch.randint(0, env.n_moves, (4, 2), generator=torch.Generator().manual_seed(1)))
    starts = torch.tensor([[0, 0], [2, 5]])
    traj = model.rollout(env, torch.tensor([0, 1]), starts, 3, True, torch.Generator().manual_seed(0))
    expected = model.walk(policy)(env, torch.tensor([0, 1]), env.cell(starts), 3, torch.Generator())
    assert torch.equal(traj.moves, expected)


# ------------------------------------------------------------------------------- end to end


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


def _train(data, method: str, out, T: int, budget=FAST) -> None:
    run_cli("train", data, "--method", method, "--T", T, "--seed", 0, "--out", out, *_sets(*budget), "--quiet")


def test_lar_eval_shows_the_heuristic_rows_after_the_random_ones(tmp_path):
    data = tiny_benchmark(tmp_path)
    for method in ("random-recurrent", "large-moves", "best-open-loop"):
        _train(data, method, tmp_path / "runs" / method, T=3)
    table = run_cli("eval", tmp_path / "runs", "--steps", "2,3", "--table", "md").output
    rows = [line for line in table.splitlines() if line.startswith("|")]
    labels = [row.split("|")[2].strip() for row in rows[2:]]
    assert labels == [
        f"{label} ({FAST_OPTIONS})" for label in ("Random views (recurrent)", "Large moves", "Best open-loop")
    ]
    assert rows[3].split("|")[1].strip() == "Heuristic" and rows[4].split("|")[1].strip() == ""
    latex = run_cli("eval", tmp_path / "runs", "--steps", "2,3", "--table", "latex").output
    assert "Heuristic" in latex and "Large moves" in latex and "Best open-loop" in latex
    best = RunDir(tmp_path / "runs" / "best-open-loop")
    table_saved = best.load_checkpoint("best")["model"]["open_loop"]
    assert table_saved.shape == (4, 2) and bool((table_saved >= 0).all())  # chosen for every start row


def test_training_the_controls_never_reads_the_test_split(tmp_path, monkeypatch):
    data = tiny_benchmark(tmp_path)
    read = []
    load_split = ViewGrid.load_split

    def recording(self, split, *args, **kwargs):
        read.append(split)
        return load_split(self, split, *args, **kwargs)

    monkeypatch.setattr(ViewGrid, "load_split", recording)
    for method in ("large-moves", "best-open-loop"):
        _train(data, method, tmp_path / method, T=3)
    assert read and "test" not in read and {"train", "val"} <= set(read)


def test_the_best_open_loop_table_beats_other_blind_moves_where_a_fixed_move_finds_the_answer(tmp_path):
    """On the one-row benchmark (only elevation row 0 shows the class) one fixed move per start
    elevation reaches row 0, so the best open-loop table should find it; large moves (+2
    elevations) reach it from rows 3 and 4 only (wrapped), random moves one time in five.

    Measured over 6 (training seed, data seed) pairs: best open-loop 99-100 % at T = 2, large
    moves 52-56 %, random-recurrent 47-54 %; every table's first moves led to row 0.
    """
    data = one_row_benchmark(tmp_path)
    accuracy = {}
    for method in ("random-recurrent", "large-moves", "best-open-loop"):
        _train(data, method, tmp_path / method, T=2, budget=BUDGET)
        accuracy[method] = evaluate_run(tmp_path / method, steps=(2,), quiet=True)["per_step"][1]
    table = RunDir(tmp_path / "best-open-loop").load_checkpoint("best")["model"]["open_loop"]
    d_elev = block_motions(2, 1)[table[:, 0].numpy(), 0]
    assert ((np.arange(5) + d_elev) % 5 == 0).all(), f"moves {d_elev.tolist()} do not all lead to row 0"
    others = max(accuracy["large-moves"], accuracy["random-recurrent"])
    assert accuracy["best-open-loop"] >= 90.0 and accuracy["best-open-loop"] >= others + 25.0, accuracy


@pytest.mark.parametrize("method", ["large-moves", "best-open-loop"])
def test_lar_show_draws_the_moves_of_a_heuristic_policy(tmp_path, method):
    data = toy_grid(tmp_path / "g.h5", with_views=True, with_valid=True)
    run = tmp_path / "run"
    _train(data, method, run, T=3)
    shown = chosen_views(run, instances=3, seed=2)
    meta, test = load_test(data)
    env = ViewGridEnv(test, meta)
    model = get_method(method).load_agent(RunDir(run)).model
    inst = torch.as_tensor(shown.instances)
    starts = env.cell(torch.as_tensor(shown.poses[:, 0]))
    moves = model.walk(model.spec.policy)(env, inst, starts, 3, torch.Generator())
    path = [starts]
    for t in range(2):
        path.append(env.move_cells(path[-1], moves[:, t]))
    assert np.array_equal(shown.poses, env.pose(torch.stack(path, dim=1)).numpy())
    out = tmp_path / "views.png"
    assert str(out) in run_cli("show", run, "--instances", "3", "--seed", "2", "--out", out).output
    assert Image.open(out).size[0] > 300
