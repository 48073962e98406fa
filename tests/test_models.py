"""The network's modules and the batched rollout: shapes, options, masks, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, Actor, Aggregator, ClassifierBank, ModelSpec, answer
from lar_cli.models.reference import reference_rollout
from lar_cli.training.configs import LookaheadConfig, MemoryConfig, PolicyConfig
from lar_cli.training.objective import hybrid_loss, scale_grad


def toy_env(n: int = 6, valid: np.ndarray | None = None, F: int = 5) -> ViewGridEnv:
    meta = ViewGridMeta(
        dataset="toy",
        grid=GridSpec((0, 30, 60), (0, 90, 180, 270), False, True),
        classes=["a", "b", "c"],
        feature_dim=F,
        motions=block_motions(1, 1),
        default_T=3,
    )
    feats = np.random.default_rng(0).normal(size=(n, 3, 4, F)).astype(np.float16)
    labs = np.arange(n) % 3
    return ViewGridEnv(SplitData(feats, labs, [str(i) for i in range(n)], valid=valid), meta)


def toy_model(env: ViewGridEnv, **kw) -> ActiveRecognizer:
    torch.manual_seed(0)
    spec = dict(
        feature_dim=env.feature_dim,
        n_moves=env.n_moves,
        n_classes=env.n_classes,
        proprio_dim=env.proprio_dim,
        n_steps=3,
        hidden=8,
        motion_dim=4,
    )
    spec.update(kw)
    return ActiveRecognizer(ModelSpec(**spec))


def test_rnn_cell_is_the_papers_recurrence():
    agg = Aggregator(4, "rnn")
    s, prev = torch.randn(3, 4), torch.randn(3, 4)
    a, _ = agg(s, (prev,))
    torch.testing.assert_close(a, torch.relu(s + agg.recur(prev)))
    lstm = Aggregator(4, "lstm")
    h, state = lstm(s, lstm.initial(3, torch.device("cpu")))
    assert h.shape == (3, 4) and len(state) == 2
    none = Aggregator(4, "none")
    assert torch.equal(none(s, none.initial(3, torch.device("cpu")))[0], s)
    with pytest.raises(ValueError):
        Aggregator(4, "gru")


@pytest.mark.parametrize("head", ["softmax", "clamp"])
def test_actor_is_a_distribution_over_allowed_moves(head):
    actor = Actor(6, 1, 5, head)
    mask = torch.tensor([[True, False, True, True, False]] * 4)
    probs = actor(torch.randn(4, 6), torch.zeros(4, 1), mask).probs
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(4))
    assert (probs[~mask] == 0).all() and (probs[mask] > 0).all()


def test_classifier_bank_has_separate_heads_and_reuses_the_last_beyond_T():
    bank = ClassifierBank(4, 3, 2)
    assert not torch.equal(bank.weight[0], bank.weight[1])
    bank.eval()
    a = torch.randn(5, 1, 4).expand(5, 3, 4).contiguous()  # same aggregate at every step
    out = bank(a)
    assert out.shape == (5, 3, 3)
    assert not torch.allclose(out[:, 0], out[:, 1])  # different weights per step
    torch.testing.assert_close(out[:, 2], out[:, 1])  # step 3 reuses the last classifier


def test_classifier_bank_equals_one_batchnorm_and_linear_per_step():
    torch.manual_seed(0)
    bank = ClassifierBank(4, 3, 3)
    with torch.no_grad():
        bank.norm_weight.uniform_(0.5, 2.0)
        bank.norm_bias.normal_()
    heads = []
    for t in range(3):
        norm, linear = torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 3)
        with torch.no_grad():
            norm.weight.copy_(bank.norm_weight[t]), norm.bias.copy_(bank.norm_bias[t])
            linear.weight.copy_(bank.weight[t].T), linear.bias.copy_(bank.bias[t])
        heads.append(torch.nn.Sequential(norm, linear))
    a = torch.randn(6, 3, 4) * 3 + 1
    for mode in ("train", "eval"):
        bank.train(mode == "train"), [h.train(mode == "train") for h in heads]
        expected = torch.stack([heads[t](a[:, t]) for t in range(3)], dim=1)
        torch.testing.assert_close(bank(a), expected)
    for t in range(3):  # training updated each step's running statistics like its own BatchNorm1d
        torch.testing.assert_close(bank.running_mean[t], heads[t][0].running_mean)
        torch.testing.assert_close(bank.running_var[t], heads[t][0].running_var)


def test_a_single_classifier_trains_on_every_step_as_one_batch():
    bank = ClassifierBank(4, 3, 1)
    a = torch.randn(6, 3, 4)
    torch.testing.assert_close(bank(a).reshape(18, 3), bank(a.reshape(18, 1, 4)).reshape(18, 3))
    with pytest.raises(ValueError):
        ClassifierBank(4, 3, 2)(torch.randn(6, 3, 4))  # 2 heads cannot be trained on 3 steps


@pytest.mark.parametrize("counted", [0, 2, 3])
def test_step_batch_norm_of_an_episode_is_batchnorm1d_at_every_step(counted):
    from lar_cli.models.parts import StepBatchNorm

    torch.manual_seed(0)
    x = (torch.randn(8, 3, 4) * torch.tensor([1.0, 2.0, 3.0])[None, :, None] + 5).requires_grad_()
    norm, reference = StepBatchNorm(4), torch.nn.BatchNorm1d(4)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5), norm.bias.normal_()
    reference.load_state_dict(norm.state_dict())
    upstream = torch.randn(8, 3, 4)
    out = norm(x, counted)
    expected = torch.stack([reference(x[:, t]) for t in range(3)], dim=1)
    torch.testing.assert_close(out, expected)
    params = (x, norm.weight, norm.bias)
    got = torch.autograd.grad((out * upstream).sum(), params)
    want = torch.autograd.grad((expected * upstream).sum(), (x, reference.weight, reference.bias))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    # the running statistics end where BatchNorm1d calls on the steps not yet counted leave them
    uncounted = torch.nn.BatchNorm1d(4)
    for t in range(counted, 3):
        uncounted(x[:, t])
    torch.testing.assert_close(norm.running_mean, uncounted.running_mean)
    torch.testing.assert_close(norm.running_var, uncounted.running_var)
    reference.load_state_dict(norm.state_dict())
    norm.eval(), reference.eval()  # every step with the running statistics
    torch.testing.assert_close(norm(x), torch.stack([reference(x[:, t]) for t in range(3)], dim=1))


@pytest.mark.parametrize("policy", ["learned", "random"])
def test_gradients_of_two_rollouts_accumulate(policy):
    """A second training rollout (which updates the running statistics) leaves the first one's graph
    intact: the gradient of both losses together is the sum of their separate gradients."""
    env = toy_env(n=12)
    model = toy_model(env, policy=policy, dropout=0.3).train()
    inst = torch.arange(12)

    def loss(seed: int) -> torch.Tensor:
        torch.manual_seed(seed)
        starts = env.random_starts(inst, torch.Generator().manual_seed(seed))
        traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(seed))
        return hybrid_loss(model, traj, env.labels[inst], 0, PolicyConfig()).total

    def gradients(*losses: torch.Tensor) -> dict[str, torch.Tensor]:
        model.zero_grad()
        sum(losses).backward()
        return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}

    state = {k: v.clone() for k, v in model.state_dict().items()}
    separate = [gradients(loss(1))]
    separate.append(gradients(loss(2)))
    model.load_state_dict(state)  # the same running statistics before the first rollout
    together = gradients(loss(1), loss(2))
    assert together.keys() == separate[0].keys() and len(together) > 5
    for name, grad in together.items():
        torch.testing.assert_close(grad, separate[0][name] + separate[1][name], msg=name)
    assert not torch.allclose(separate[0]["sensor.view.weight"], separate[1]["sensor.view.weight"])


@pytest.mark.parametrize("cell", ["rnn", "lstm"])
def test_a_differentiable_rollout_explores_the_episode_a_plain_one_does(cell):
    """With gradients, the rollout takes the same moves and computes the same aggregates."""
    env = toy_env(n=12)
    model = toy_model(env, cell=cell, dropout=0.5, view_dropout=0.3).train()
    inst = torch.arange(12)
    starts = env.random_starts(inst, torch.Generator().manual_seed(1))
    torch.manual_seed(3)
    with torch.no_grad():
        plain = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(5))
    torch.manual_seed(3)
    traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(5))
    assert traj.aggregates.requires_grad and torch.equal(traj.moves, plain.moves)
    torch.testing.assert_close(traj.aggregates, plain.aggregates, atol=1e-5, rtol=1e-5)
    first = model.actor(plain.aggregates[:, 0], traj.proprio[:, 0], None)
    torch.testing.assert_close(traj.move_log_probs[:, 0], first.log_prob(traj.moves[:, 0]))


def test_rollout_is_batched_deterministic_and_follows_its_moves():
    env = toy_env()
    model = toy_model(env)
    inst = torch.arange(6)
    starts = env.random_starts(inst, torch.Generator().manual_seed(1))
    one = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(5))
    two = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(5))
    assert torch.equal(one.moves, two.moves) and torch.equal(one.poses, two.poses)
    assert torch.equal(one.poses[:, 0], starts)
    for t in range(2):
        assert torch.equal(env.cell(one.poses[:, t + 1]), env.move_cells(env.cell(one.poses[:, t]), one.moves[:, t]))
        assert torch.equal(one.move_vectors[:, t + 1], env.motions[one.moves[:, t]].float())
    assert (one.move_vectors[:, 0] == 0).all()
    assert one.aggregates.shape == (6, 3, 8) and one.move_log_probs.shape == (6, 2)
    # greedy moves are the arg-max of the policy at the previous aggregate
    model.eval()
    greedy = model.rollout(env, inst, starts, 2, True, torch.Generator())
    policy = model.actor(greedy.aggregates[:, 0], greedy.proprio[:, 0], None)
    assert torch.equal(greedy.moves[:, 0], policy.logits.argmax(dim=1))


def test_masked_views_are_never_visited_by_the_learned_policy():
    valid = np.zeros((6, 3, 4), dtype=bool)
    valid[:, 1, :2] = True
    env = toy_env(valid=valid)
    model = toy_model(env)
    inst = torch.arange(6).repeat(20)
    starts = env.random_starts(inst, torch.Generator().manual_seed(0))
    traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))
    assert set(map(tuple, traj.poses.reshape(-1, 2).tolist())) <= {(1, 0), (1, 1)}


def test_sensor_merge_is_a_linear_map_of_view_and_motion_together():
    from lar_cli.models import Sensor

    sensor = Sensor(5, 8, 4, 0.0, 0.0).eval()
    moves = torch.tensor([[0, 1], [-2, 3], [1, 0]])
    table = sensor.motion_table(moves)
    torch.testing.assert_close(table[0], sensor.motion(torch.zeros(2)))  # row 0: no motion
    view = torch.randn(3, 5)
    joint = torch.cat([sensor.view.weight, sensor.motion[2].weight], dim=1)  # Linear(concat)
    pre = torch.cat([view, sensor.motion[:2](moves.float())], dim=1) @ joint.T + sensor.view.bias
    s = sensor(sensor.prepare(view, None), table[1:], None)
    torch.testing.assert_close(s, sensor.norm(sensor.fuse(torch.relu(pre))))
    assert Sensor(5, 8, 0, 0.0, 0.0).motion_table(moves) is None  # the single-view net ignores motion


def test_proprioception_can_be_switched_off():
    env = toy_env()
    with_p, without = toy_model(env), toy_model(env, proprio_dim=0)
    assert with_p.actor.linear.in_features == 8 + 1 and without.actor.linear.in_features == 8


def test_readouts_first_and_average():
    env = toy_env()
    model = toy_model(env, policy="random", n_steps=1, cell="none", motion_dim=0)
    inst, starts = torch.arange(6), torch.zeros(6, 2, dtype=torch.long)
    step, poses, _ = answer(model, env, inst, starts, 3, True, torch.Generator().manual_seed(2), "step")
    avg, poses_avg, _ = answer(model, env, inst, starts, 3, True, torch.Generator().manual_seed(2), "average")
    assert torch.equal(poses, poses_avg)
    mean_probs = step.exp().cumsum(dim=1) / torch.arange(1, 4)[None, :, None]
    torch.testing.assert_close(avg.exp(), mean_probs)
    first, fposes, _ = answer(model, env, inst, starts, 3, True, torch.Generator(), "first")
    torch.testing.assert_close(first, step[:, :1].expand(-1, 3, -1))
    assert (fposes == starts[:, None]).all()


def test_scale_grad_scales_only_the_gradient():
    x = torch.ones(3, requires_grad=True)
    y = scale_grad(x, 0.25)
    assert torch.equal(y, x)
    y.sum().backward()
    torch.testing.assert_close(x.grad, torch.full((3,), 0.25))


def _grads(model, lam, env, part):
    torch.manual_seed(0)
    inst = torch.arange(6)
    starts = torch.zeros(6, 2, dtype=torch.long)
    traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))
    losses = hybrid_loss(model, traj, env.labels, 0, LookaheadConfig(lam=lam))
    model.zero_grad()
    losses.total.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None and n.startswith(part)}


def test_lookahead_loss_weights_the_trunk_by_lambda_but_not_lookahead():
    env = toy_env()
    model = toy_model(env, lookahead=True, policy="random")  # no REINFORCE term in the way
    base = {k: v for k, v in _grads(model, 0.0, env, "").items()}
    one, two = _grads(model, 1.0, env, ""), _grads(model, 2.0, env, "")
    for name in one:
        if name.startswith("lookahead"):
            torch.testing.assert_close(one[name], two[name])  # LOOKAHEAD learns at full weight
        elif name.startswith("sensor.view."):
            # trunk gradient = SM part + lambda * LA part
            torch.testing.assert_close(two[name] - base[name], 2 * (one[name] - base[name]))
            assert not torch.allclose(one[name], base[name])


def test_reinforce_sums_over_steps_and_reaches_actor_and_sensor():
    env = toy_env()
    model = toy_model(env)
    inst, starts = torch.arange(6), torch.zeros(6, 2, dtype=torch.long)
    traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))
    losses = hybrid_loss(model, traj, env.labels, 0, PolicyConfig())
    correct_T = losses.correct[:, -1].float()
    reward = correct_T - (env.labels == 0).float()
    expected = -(traj.move_log_probs.sum(dim=1) * reward).mean()
    assert losses.reinforce == pytest.approx(float(expected.detach()), rel=1e-5)
    # the REINFORCE term alone trains the actor and, through a_{t-1}, the sensor
    model.zero_grad()
    expected.backward()
    assert model.actor.linear.weight.grad.abs().sum() > 0
    assert model.sensor.view.weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.classifier.parameters())


def test_a_term_of_the_loss_reads_its_options_from_the_config_of_its_family():
    env = toy_env()
    model = toy_model(env)  # a learned policy: the REINFORCE term needs a PolicyConfig's options
    traj = model.rollout(env, torch.arange(6), torch.zeros(6, 2, dtype=torch.long), 3, False, torch.Generator())
    with pytest.raises(TypeError, match="REINFORCE term needs a PolicyConfig, not a MemoryConfig"):
        hybrid_loss(model, traj, env.labels, 0, MemoryConfig())


@pytest.mark.parametrize("detach", [True, False])
def test_detached_lookahead_target_gets_no_lookahead_gradient(detach):
    env = toy_env()
    model = toy_model(env, lookahead=True, policy="random")
    inst, starts = torch.arange(6), torch.zeros(6, 2, dtype=torch.long)

    def grad_at_last_aggregate(lam: float) -> torch.Tensor:
        traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))
        traj.aggregates.retain_grad()
        hybrid_loss(model, traj, env.labels, 0, LookaheadConfig(lam=lam, detach_target=detach)).total.backward()
        return traj.aggregates.grad[:, -1].clone()

    # a_T is only ever a forecast target, so the look-ahead part of its gradient shows detaching
    la_part = grad_at_last_aggregate(1.0) - grad_at_last_aggregate(0.0)
    assert (la_part.abs().max() == 0) == detach


def test_the_entropy_bonus_adds_the_summed_entropy_and_flattens_the_policy():
    env = toy_env()
    model = toy_model(env)
    inst, starts = torch.arange(6), torch.zeros(6, 2, dtype=torch.long)

    def rollout():
        return model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(0))

    plain, bonus = (
        hybrid_loss(model, rollout(), env.labels, 0, PolicyConfig()),
        hybrid_loss(model, rollout(), env.labels, 0, PolicyConfig(entropy=0.5)),
    )
    traj = rollout()
    torch.testing.assert_close(bonus.total, plain.total - 0.5 * traj.entropy.sum(dim=1).mean())
    # a step down the bonus alone raises the entropy of the same choices
    before = traj.entropy.sum()
    model.zero_grad()
    (-traj.entropy.sum()).backward()
    with torch.no_grad():
        for p in model.actor.parameters():
            p -= 0.5 * p.grad
    assert rollout().entropy.sum() > before


def test_batch_baseline_is_the_mean_of_the_other_episodes():
    from lar_cli.training.objective import reward_baseline

    correct = torch.tensor([True, False, True, True])
    labels = torch.tensor([0, 1, 0, 2])
    torch.testing.assert_close(reward_baseline(correct, labels, 0, "batch"), torch.tensor([2, 3, 2, 2]) / 3)
    torch.testing.assert_close(reward_baseline(correct, labels, 0, "majority"), torch.tensor([1.0, 0, 1, 0]))
    with pytest.raises(ValueError):
        reward_baseline(correct, labels, 0, "learned")


def test_actor_norm_makes_the_policy_independent_of_the_aggregate_scale():
    actor = Actor(6, 0, 5, "softmax", normalize=True)
    a = torch.relu(torch.randn(4, 6)) + 0.1
    empty = torch.zeros(4, 0)
    scaled = actor(10 * a, empty, None).logits
    torch.testing.assert_close(actor(a, empty, None).logits, scaled, atol=1e-4, rtol=1e-4)
    plain = Actor(6, 0, 5, "softmax")
    assert not torch.allclose(plain(a, empty, None).logits, plain(10 * a, empty, None).logits)


def test_gumbel_sampling_follows_the_distribution_and_the_generator():
    from lar_cli.models.recognizer import gumbel_noise, sample

    probs = torch.tensor([0.5, 0.3, 0.2, 0.0])
    logp = probs.log().expand(20000, 4)

    def draw(seed: int) -> torch.Tensor:
        return sample(logp, gumbel_noise(logp.shape, torch.Generator().manual_seed(seed), logp.device))

    draws = draw(0)
    freq = torch.bincount(draws, minlength=4).float() / len(draws)
    torch.testing.assert_close(freq, probs, atol=0.015, rtol=0)
    assert torch.equal(draws, draw(0)) and not torch.equal(draws, draw(1))


@pytest.mark.parametrize(
    "cell,dropout,policy",
    [
        ("rnn", 0.0, "learned"),
        ("lstm", 0.0, "learned"),
        ("rnn", 0.4, "learned"),
        ("lstm", 0.4, "random"),
        ("rnn", 0.4, "random"),
    ],
)
def test_replayed_gradients_equal_those_of_the_step_by_step_graph(cell, dropout, policy):
    """Exploring then replaying is an optimisation: every parameter gets the gradient, and the
    running statistics the values, that a step-by-step rollout with autograd gives."""
    env = toy_env(n=12)
    model = toy_model(env, cell=cell, lookahead=True, dropout=dropout, view_dropout=dropout, policy=policy).train()
    inst = torch.arange(12)
    starts = env.random_starts(inst, torch.Generator().manual_seed(1))

    def gradients(trajectory) -> dict[str, torch.Tensor]:
        model.zero_grad()
        hybrid_loss(model, trajectory, env.labels[inst], 0, LookaheadConfig(baseline="batch")).total.backward()
        return {name: p.grad.clone() for name, p in model.named_parameters()}

    before = {k: v.clone() for k, v in model.state_dict().items()}
    torch.manual_seed(7)
    replayed = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(2))
    replayed_grads, replayed_state = gradients(replayed), {k: v.clone() for k, v in model.state_dict().items()}
    model.load_state_dict(before)
    torch.manual_seed(7)
    masks = model.sensor.dropout_masks(12, 3, env.device)
    reference = reference_rollout(model, env, inst, starts, replayed.moves, masks)
    torch.testing.assert_close(replayed.aggregates, reference.aggregates)
    stepwise = gradients(reference)
    assert stepwise.keys() == replayed_grads.keys()
    for name, grad in stepwise.items():
        assert grad.abs().sum() > 0, name
        torch.testing.assert_close(replayed_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)
    for name, value in model.state_dict().items():
        if not name.endswith("num_batches_tracked"):  # (not counted, see StepBatchNorm)
            torch.testing.assert_close(replayed_state[name], value, msg=name)


@pytest.mark.parametrize("train", [True, False])
def test_random_moves_are_sensed_all_at_once_as_step_by_step(train):
    env = toy_env(n=12)
    model = toy_model(env, policy="random").train(train)
    inst = torch.arange(12)
    starts = env.random_starts(inst, torch.Generator().manual_seed(1))
    traj = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(4))  # replayed
    assert traj.aggregates.requires_grad
    with torch.no_grad():
        stepwise = model.rollout(env, inst, starts, 3, False, torch.Generator().manual_seed(4))
        assert torch.equal(stepwise.moves, traj.moves)
        torch.testing.assert_close(stepwise.aggregates, traj.aggregates, atol=1e-5, rtol=1e-5)
        for t in range(2):
            assert torch.equal(
                env.cell(traj.poses[:, t + 1]), env.move_cells(env.cell(traj.poses[:, t]), traj.moves[:, t])
            )


def test_a_loaded_sensor_standardises_with_the_loaded_statistics():
    from lar_cli.models import Sensor

    trained = Sensor(5, 8, 4, 0.0, 0.0)
    trained.set_standardisation(torch.arange(5.0), torch.full((5,), 2.0))
    loaded = Sensor(5, 8, 4, 0.0, 0.0)
    loaded.load_state_dict(trained.state_dict())
    views = torch.randn(3, 5)
    torch.testing.assert_close(loaded.prepare(views, None), (views - torch.arange(5.0)) / 2.0)
    assert {k for k in trained.state_dict() if k.startswith("feat_")} == {"feat_mean", "feat_scale"}
