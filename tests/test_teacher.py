"""The one-step policy teacher: its moves, its loss term, and what it teaches."""

from __future__ import annotations

import pytest
import torch

from lar_cli.evaluation.evaluate import evaluate_run
from lar_cli.models import answer
from lar_cli.models.walks import Replay
from lar_cli.training.configs import PolicyConfig
from lar_cli.training.objective import hybrid_loss
from lar_cli.training.teacher import candidate_moves, recognition_score, teacher_moves, true_class_log_odds
from tests._train_data import BUDGET, pointer_benchmark
from tests.conftest import run_cli
from tests.test_heuristics import random_view_env
from tests.test_models import toy_env, toy_model


def test_log_odds_order_moves_as_the_true_class_probability_does_without_saturating():
    scores = torch.tensor([[[2.0, 0.0, -1.0], [0.5, 0.4, 0.3], [40.0, 0.0, 0.0], [60.0, 0.0, 0.0]]])
    odds = true_class_log_odds(scores, torch.tensor([0]))
    p = torch.softmax(scores, dim=2)[..., 0]
    torch.testing.assert_close(odds[0, :2], (p / (1 - p)).log()[0, :2])
    # p rounds to 1 for the last two in float32; their log-odds still tell them apart
    assert p[0, 2] == p[0, 3] == 1.0 and odds[0, 3] > odds[0, 2] > odds[0, 0] > odds[0, 1]


@torch.no_grad()
def rolled_out_odds(model, env, instances, trajectory, labels) -> torch.Tensor:
    """The teacher's scores done the slow way, (N, T-1, M): every allowed move rolled out from
    the start, one by one (-inf where a move is not allowed)."""
    starts, taken = trajectory.poses[:, 0], trajectory.moves
    choices = []
    for t in range(1, taken.shape[1] + 1):
        odds = torch.full((len(instances), env.n_moves), float("-inf"))
        allowed = env.move_mask_cells(instances, env.cell(trajectory.poses[:, t - 1]))
        for move in range(env.n_moves):
            moves = torch.cat([taken[:, : t - 1], torch.full((len(instances), 1), move)], dim=1)
            log_probs = answer(model, env, instances, starts, t + 1, True, torch.Generator(), "step", Replay(moves))[0]
            truth = log_probs[:, -1].gather(1, labels[:, None])[:, 0]
            rest = log_probs[:, -1].scatter(1, labels[:, None], float("-inf")).logsumexp(dim=1)
            odds[:, move] = torch.where(allowed[:, move], truth - rest, float("-inf"))
        choices.append(odds)
    return torch.stack(choices, dim=1)


def rolled_out_teacher(model, env, instances, trajectory, labels) -> torch.Tensor:
    """The teacher of every move done the slow way: the best of :func:`rolled_out_odds`."""
    return rolled_out_odds(model, env, instances, trajectory, labels).argmax(dim=2)


def explored(env, model, T: int = 4):
    """Random-move episodes from every start row of every scene, as the teacher receives them."""
    instances = torch.arange(env.n_instances).repeat(4)
    starts = torch.stack([torch.arange(4).repeat_interleave(env.n_instances), torch.zeros(len(instances))], 1).long()
    with torch.no_grad():
        trajectory = model.rollout(env, instances, starts, T, False, torch.Generator().manual_seed(1), "random")
    return instances, starts, trajectory


def test_the_teacher_picks_the_allowed_move_whose_rollout_best_names_the_true_class():
    env, model = random_view_env(masked=True)
    model.train()
    instances, _, trajectory = explored(env, model)
    labels = env.labels[instances]
    moves = teacher_moves(model, env, instances, trajectory, recognition_score(model, labels))
    assert model.training and moves.shape == (len(instances), 3)
    assert torch.equal(moves, rolled_out_teacher(model, env, instances, trajectory, labels))
    assert len(moves.unique()) > 1  # not one move for every episode: the choice depends on the views


def test_the_teacher_term_adds_the_weighted_cross_entropy_and_teaches_the_moves():
    env = toy_env()
    model = toy_model(env)
    inst, starts = torch.arange(6), torch.zeros(6, 2, dtype=torch.long)
    wanted = torch.randint(0, env.n_moves, (6, 2), generator=torch.Generator().manual_seed(0))

    def rollout():
        return model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))

    plain = hybrid_loss(model, rollout(), env.labels, 0, PolicyConfig())
    taught = hybrid_loss(model, rollout(), env.labels, 0, PolicyConfig(teacher=0.5), teacher_moves=wanted)
    traj = rollout()
    ce = -traj.choice_log_probs.gather(2, wanted[..., None]).sum() / 6
    torch.testing.assert_close(taught.total, plain.total + 0.5 * ce)
    assert taught.teacher == float(ce.detach()) and plain.teacher == 0.0
    # a step down the term alone makes the teacher's moves likelier at the same choices
    model.zero_grad()
    ce.backward()
    with torch.no_grad():
        for p in model.actor.parameters():
            p -= 0.5 * p.grad
    assert rollout().choice_log_probs.gather(2, wanted[..., None]).sum() > -ce * 6


def test_a_taught_policy_follows_what_it_sees_where_no_fixed_sweep_can(tmp_path):
    """On the pointer benchmark only the views say where the class is: a content-blind policy
    finds it 2 times in 7. Measured over 4 (data, training) seed pairs at T = 2: the taught
    active RNN 97.9-99.7 %, random-recurrent 42.6-47.0 % (REINFORCE alone: 85.4-99.1 %)."""
    data = pointer_benchmark(tmp_path)
    accuracy = {}
    for method, extra in (("random-recurrent", ()), ("active-rnn", ("teacher=1",))):
        sets = [item for key in (*BUDGET, *extra) for item in ("--set", key)]
        out = tmp_path / method
        run_cli("train", data, "--method", method, "--T", 2, "--seed", 0, "--out", out, *sets, "--quiet")
        accuracy[method] = evaluate_run(out, steps=(2,), quiet=True)["per_step"][1]
    assert accuracy["active-rnn"] >= 90.0 and accuracy["active-rnn"] >= accuracy["random-recurrent"] + 30.0, accuracy


@pytest.mark.parametrize("cell", ["rnn", "lstm", "none"])
def test_branching_every_choice_at_once_is_branching_each_choice_on_its_own(cell):
    env, model = random_view_env(cell=cell, masked=True)
    instances, starts, trajectory = explored(env, model)
    every = torch.arange(env.n_moves).expand(len(instances), 3, -1)
    walk = Replay(trajectory.moves)
    aggregates, cells = model.branch_choices(env, instances, starts, walk, every)
    assert aggregates.shape == (len(instances), 3, env.n_moves, 8)
    for t in range(1, 4):
        alone, alone_cells, _ = model.branch_states(env, instances, starts, t + 1, walk)
        torch.testing.assert_close(aggregates[:, t - 1], alone)
        assert torch.equal(cells[:, t - 1], alone_cells)


def test_the_candidates_are_the_policys_likeliest_half_and_distinct_others_drawn_at_random():
    env, model = random_view_env()
    _, _, trajectory = explored(env, model)
    trajectory.choice_log_probs = torch.randn(
        (*trajectory.moves.shape, env.n_moves), generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(candidate_moves(trajectory, env.n_moves, 0, None)[0, 0], torch.arange(env.n_moves))
    draws = [candidate_moves(trajectory, env.n_moves, 5, torch.Generator().manual_seed(s)) for s in range(2)]
    likeliest = trajectory.choice_log_probs.topk(3, dim=2).indices
    for chosen in draws:
        assert chosen.shape == (*trajectory.moves.shape, 5)
        assert (chosen.diff(dim=2) > 0).all()  # distinct, in motion-set order
        assert (likeliest[..., :, None] == chosen[..., None, :]).any(dim=3).all()  # the policy's top 3 always in
    assert not torch.equal(draws[0], draws[1])  # the other two are drawn


def test_a_teacher_of_some_moves_picks_the_best_allowed_candidate_of_the_rollouts():
    env, model = random_view_env(masked=True)
    model.train()
    instances, _, trajectory = explored(env, model)
    trajectory.choice_log_probs = torch.randn(
        (*trajectory.moves.shape, env.n_moves), generator=torch.Generator().manual_seed(0)
    )
    labels = env.labels[instances]
    judge = recognition_score(model, labels)
    moves = teacher_moves(model, env, instances, trajectory, judge, 4, torch.Generator().manual_seed(2))
    candidates = candidate_moves(trajectory, env.n_moves, 4, torch.Generator().manual_seed(2))
    odds = rolled_out_odds(model, env, instances, trajectory, labels)  # (N, T-1, M), -inf where not allowed
    best = candidates.gather(2, odds.gather(2, candidates).argmax(dim=2, keepdim=True))[..., 0]
    assert torch.equal(moves, best)
    assert not torch.equal(moves, odds.argmax(dim=2))  # four of the moves are not always enough
