"""The prior active methods: per-pose classifiers, information-driven moves, fusion, early stop."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.data.motions import block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method, method_names
from lar_cli.methods.perpose import EvidencePool, PerPoseBank, choose_pool, train_bank
from lar_cli.methods.prior import (
    InformationGainAgent,
    entropy,
    expected_information_gain,
    fuse,
    fused_entropies,
    likelihood_terms,
)
from lar_cli.training.configs import PriorConfig
from lar_cli.training.context import TrainContext

N_ELEV, N_AZIM, FEAT, N_CLASSES = 2, 4, 8, 3
INFORMATIVE = (1, 2)  # the only pose whose view tells the classes apart
FAST = PriorConfig(lr=0.05, batch_size=32, epochs=30, patience=5)


def _meta() -> ViewGridMeta:
    # moves of up to one elevation and two azimuths: every pose of the 2x4 grid is one move away
    return ViewGridMeta(
        dataset="toy",
        grid=GridSpec((0.0, 30.0), (0.0, 90.0, 180.0, 270.0), False, True),
        classes=["a", "b", "c"],
        feature_dim=FEAT,
        motions=block_motions(1, 2),
        default_T=3,
    )


def _split(n: int, seed: int, valid: np.ndarray | None = None) -> SplitData:
    rng = np.random.default_rng(seed)
    labs = np.arange(n) % N_CLASSES
    feats = rng.normal(size=(n, N_ELEV, N_AZIM, FEAT))
    feats[:, INFORMATIVE[0], INFORMATIVE[1], :N_CLASSES] += 4.0 * np.eye(N_CLASSES)[labs]
    return SplitData(feats.astype(np.float16), labs, [f"i{i}" for i in range(n)], valid=valid)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> RunDir:
    """One trained prior-method run on the toy grid (the three rows train the same way)."""
    method = get_method("seqdp")
    run = RunDir(tmp_path_factory.mktemp("prior") / "run")
    run.write_config({"method": "seqdp", "seed": 0, "T": 3, "kind": "sun360", "hparams": FAST.to_dict()})
    method.train(TrainContext(run, _meta(), _split(90, 1), _split(30, 2), FAST, seed=0, T=3))
    return run


def _agent(run: RunDir, name: str) -> InformationGainAgent:
    return get_method(name).load_agent(run)


def _episodes(n: int = 30, valid: np.ndarray | None = None):
    env = ViewGridEnv(_split(n, 3, valid), _meta())
    return env, torch.arange(n), torch.zeros((n, 2), dtype=torch.long)


def test_the_three_rows_are_registered_in_order():
    names = method_names()
    rows = ["transinformation", "seqdp", "transinformation-seqdp"]
    assert [n for n in names if n in rows] == rows
    assert names.index("transinformation") > names.index("chance")
    methods = [get_method(n) for n in rows]
    assert [m.label for m in methods] == ["Transinformation", "SeqDP", "Transinformation + SeqDP"]
    assert {m.group for m in methods} == {"prior"}
    assert [(m.fuse_views, m.early_stop) for m in methods] == [(False, True), (True, False), (True, True)]


def test_information_criterion_moves_to_the_informative_pose_and_fusion_becomes_certain(trained):
    env, instances, starts = _episodes()
    rollout = _agent(trained, "seqdp").rollout(env, instances, starts, T=3, generator=torch.Generator().manual_seed(0))
    assert rollout.poses[:, 1].tolist() == [list(INFORMATIVE)] * len(instances)
    first = rollout.log_probs[:, 0].exp().max(1).values
    fused = rollout.log_probs[:, 1].exp().max(1).values
    assert first.max() < 0.7  # the noise view at the start says little
    assert fused.median() > 0.95
    correct = rollout.log_probs[:, 1].argmax(1) == env.labels
    assert correct.float().mean() > 0.9


def test_fusion_equals_the_closed_form_product_of_posteriors_over_the_prior(trained):
    env, instances, _ = _episodes()
    starts = env.random_starts(instances, torch.Generator().manual_seed(4))
    agent = _agent(trained, "seqdp")
    rollout = agent.rollout(env, instances, starts, T=4, generator=torch.Generator().manual_seed(1))
    cells = env.cell(rollout.poses)  # (B, T)
    per_view = torch.stack(
        [agent.bank.log_posteriors(env.observe_cells(instances, cells[:, t]), cells[:, t]) for t in range(4)],
        dim=1,
    )  # (B, T, C)
    first_visit = torch.ones_like(cells, dtype=torch.bool)
    for t in range(1, 4):  # a revisited pose's evidence is already in the belief
        first_visit[:, t] = (cells[:, :t] != cells[:, t : t + 1]).all(1)
    for t in range(4):
        used = first_visit[:, : t + 1, None].float()
        closed = torch.log_softmax((per_view[:, : t + 1] * used).sum(1) - (used.sum(1) - 1) * agent.log_freq, dim=1)
        torch.testing.assert_close(rollout.log_probs[:, t], closed, atol=1e-4, rtol=1e-4)


def test_fuse_is_bayes_rule_with_independent_views():
    log_freq = torch.log(torch.tensor([0.5, 0.25, 0.25]))
    a = torch.log(torch.tensor([[0.2, 0.3, 0.5]]))
    b = torch.log(torch.tensor([[0.6, 0.2, 0.2]]))
    expected = torch.tensor([0.2 * 0.6 / 0.5, 0.3 * 0.2 / 0.25, 0.5 * 0.2 / 0.25])
    torch.testing.assert_close(fuse(a, b, log_freq).exp()[0], expected / expected.sum())


def test_information_gain_prefers_evidence_that_separates_the_believed_classes():
    log_belief = torch.log(torch.tensor([[0.5, 0.5, 1e-9]]))
    log_freq = torch.log(torch.full((3,), 1 / 3))
    sharp = torch.log(torch.tensor([[0.98, 0.01, 0.01], [0.01, 0.98, 0.01]]))
    flat = torch.log(torch.full((2, 3), 1 / 3))
    terms = likelihood_terms(torch.stack([flat, sharp])[None], log_freq)  # (1, M=2, S=2, 2C)
    weight = torch.ones((1, 2, 2))
    gain = expected_information_gain(log_belief, terms, weight)[0]
    assert gain[0].abs() < 1e-5 and gain[1] > 0.5  # uninformative view: no gain
    weight[0, 1] = 0.0  # no sampled instance has that view: it counts as no gain
    assert expected_information_gain(log_belief, terms, weight)[0, 1] == 0


def test_fused_entropies_shortcut_equals_fusing_then_taking_the_entropy():
    gen = torch.Generator().manual_seed(0)
    log_freq = torch.log_softmax(torch.randn(5, generator=gen), 0)
    log_belief = torch.log_softmax(3 * torch.randn((4, 5), generator=gen), 1)
    log_post = torch.log_softmax(4 * torch.randn((4, 7, 5), generator=gen), 2)
    direct = entropy(fuse(log_belief[:, None, :], log_post, log_freq))
    shortcut = fused_entropies(log_belief, likelihood_terms(log_post, log_freq))
    torch.testing.assert_close(shortcut, direct, atol=1e-4, rtol=1e-4)


def _constant_agent(early_stop: bool) -> InformationGainAgent:
    """Every view says class 0 with probability 0.6: the hypothesis never changes."""
    n_poses = N_ELEV * N_AZIM
    bias = torch.log(torch.tensor([0.6, 0.2, 0.2])).expand(n_poses, 3).clone()
    bank = PerPoseBank(torch.zeros((n_poses, FEAT, 3)), bias, torch.zeros(FEAT), torch.ones(FEAT))
    pool = EvidencePool.from_labels(
        bias.expand(6, n_poses, 3).clone(), torch.ones((6, n_poses), dtype=torch.bool), torch.arange(6) % 3, 3
    )
    return InformationGainAgent(bank, pool, torch.log(torch.full((3,), 1 / 3)), True, early_stop, mc_samples=4)


def test_early_stop_keeps_answer_and_pose_once_the_hypothesis_repeats():
    env, instances, starts = _episodes(6)
    stopping = _constant_agent(early_stop=True).rollout(env, instances, starts, T=5)
    running = _constant_agent(early_stop=False).rollout(env, instances, starts, T=5)
    for t in (2, 3, 4):  # stopped after the second view
        assert torch.equal(stopping.poses[:, t], stopping.poses[:, 1])
        assert torch.equal(stopping.log_probs[:, t], stopping.log_probs[:, 1])
    assert torch.equal(running.log_probs[:, 1], stopping.log_probs[:, 1])
    # without the stop it keeps choosing unseen poses, each making the fused belief surer
    assert all(len(set(row)) == 5 for row in env.cell(running.poses).tolist())
    assert (running.log_probs[:, 4, 0] > running.log_probs[:, 1, 0]).all()


def test_transinformation_answers_with_the_current_view_only(trained):
    env, instances, starts = _episodes()
    agent = _agent(trained, "transinformation")
    rollout = agent.rollout(env, instances, starts, T=3, generator=torch.Generator().manual_seed(0))
    last = rollout.poses[:, 2]
    alone = agent.bank.log_posteriors(env.observe_cells(instances, env.cell(last)), env.cell(last))
    torch.testing.assert_close(rollout.log_probs[:, 2], alone)


def test_invalid_views_are_never_visited(trained):
    valid = np.ones((30, N_ELEV, N_AZIM), dtype=bool)
    valid[::2, INFORMATIVE[0], INFORMATIVE[1]] = False  # half the episodes lack the good view
    env, instances, starts = _episodes(valid=valid)
    rollout = _agent(trained, "transinformation-seqdp").rollout(env, instances, starts, T=4)
    seen = rollout.poses[::2].reshape(-1, 2).tolist()
    assert list(INFORMATIVE) not in seen
    assert rollout.poses[1::2, 1].tolist() == [list(INFORMATIVE)] * 15


def test_rollouts_are_reproducible_for_a_seed(trained):
    env, instances, _ = _episodes()
    starts = env.random_starts(instances, torch.Generator().manual_seed(0))
    agent = _agent(trained, "seqdp")
    a = agent.rollout(env, instances, starts, T=4, generator=torch.Generator().manual_seed(7))
    b = agent.rollout(env, instances, starts, T=4, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.poses, b.poses) and torch.equal(a.log_probs, b.log_probs)
    c = agent.rollout(env, instances, starts, T=4)  # no generator: seeded from the run's seed
    d = agent.rollout(env, instances, starts, T=4)
    assert torch.equal(c.poses, d.poses)


def test_training_resumes_to_the_same_result_and_keeps_each_poses_best_epoch(tmp_path):
    train, val = _split(60, 5), _split(30, 6)
    config = replace(FAST, l2=1e-3, epochs=6, patience=100)
    straight = train_bank(RunDir(tmp_path / "a"), train, val, N_CLASSES, config, seed=0)
    resumed_run = RunDir(tmp_path / "b")
    train_bank(resumed_run, train, val, N_CLASSES, replace(config, epochs=3), seed=0)
    resumed = train_bank(resumed_run, train, val, N_CLASSES, config, seed=0)
    torch.testing.assert_close(resumed.weight, straight.weight)
    assert [r["epoch"] for r in resumed_run.read_metrics()] == [1, 2, 3, 4, 5, 6]
    # pure-noise poses overfit: their selected weights are an early epoch's, not the last one's
    last = resumed_run.load_checkpoint("last")
    noise_pose = 0
    assert not torch.equal(last["weight"][noise_pose], resumed.weight[noise_pose])


def test_evidence_pool_is_a_small_class_balanced_sample(trained):
    rows = choose_pool(np.array([0] * 50 + [1] * 5 + [2] * 20), per_class=10, seed=0)
    assert np.bincount(np.array([0] * 50 + [1] * 5 + [2] * 20)[rows]).tolist() == [10, 5, 10]
    state = trained.load_checkpoint("best")
    assert state["pool"]["log_post"].shape == (90, N_ELEV * N_AZIM, N_CLASSES)  # 30 per class < 100
    shapes = {key: tuple(value.shape) for key, value in state["pool"].items()}
    assert shapes == {"log_post": (90, 8, N_CLASSES), "valid": (90, 8), "labels": (90,)}  # no features


def test_pool_sampling_follows_the_belief():
    labels = torch.tensor([0, 0, 1, 2, 2, 2])
    pool = EvidencePool.from_labels(torch.zeros((6, 1, 3)), torch.ones((6, 1), dtype=torch.bool), labels, 3)
    belief = torch.tensor([[0.0, 1.0, 0.0], [0.5, 0.0, 0.5]])
    rows = pool.sample(belief, 400, torch.Generator().manual_seed(0))
    assert set(pool.labels[rows[0]].tolist()) == {1}
    drawn = pool.labels[rows[1]]
    assert set(drawn.tolist()) == {0, 2} and abs(float((drawn == 0).float().mean()) - 0.5) < 0.1
    assert set(rows[1][drawn == 2].tolist()) == {3, 4, 5}  # every instance of a class is used


def test_bad_options_are_one_line_errors(trained, tmp_path):
    with pytest.raises(LarError, match=r"^--set: bad option l2=-1.0 \(must be >= 0\), mc_samples=0 \(must be > 0\)$"):
        PriorConfig.for_kind("sun360").with_values({"mc_samples": "0", "l2": "-1"}, "--set")
    # a run whose config.json was edited by hand is refused by name when its agent is loaded
    run = RunDir(tmp_path / "edited")
    run.write_config({**trained.read_config(), "hparams": {**FAST.to_dict(), "mc_chunk": 2.5}})
    with pytest.raises(LarError, match=r"edited/config.json: bad option mc_chunk=2.5 \(expected an integer\)"):
        get_method("seqdp").load_agent(run)


def test_a_pose_without_training_views_answers_with_the_prior(tmp_path):
    valid = np.ones((60, N_ELEV, N_AZIM), dtype=bool)
    valid[:, 0, 3] = False
    train = _split(60, 5, valid)
    train.labs[:] = np.r_[np.zeros(40, dtype=np.int64), np.ones(10, dtype=np.int64), np.full(10, 2)]
    config = replace(FAST, l2=1e-3, epochs=2)
    bank = train_bank(RunDir(tmp_path / "run"), train, _split(30, 6), N_CLASSES, config, seed=0)
    posterior = bank.log_posteriors(torch.randn((5, FEAT)), torch.full((5,), 3)).exp()
    expected = torch.tensor([41.0, 11.0, 11.0]) / 63.0  # Laplace-smoothed training frequencies
    torch.testing.assert_close(posterior, expected.expand(5, 3), atol=1e-4, rtol=1e-4)


def test_runs_sharing_a_folder_train_one_bank_and_copy_it(tmp_path, monkeypatch):
    """The three prior rows train identical banks: with a shared folder the second run copies
    the first's bank and epoch records instead of training; other settings train anew."""
    from lar_cli.methods import perpose

    train, val, shared = _split(60, 5), _split(30, 6), tmp_path / "shared"
    config = replace(FAST, epochs=4, patience=100)

    def context(name: str, data: str = "sha", settings: PriorConfig = config, seed: int = 0) -> TrainContext:
        run = RunDir(tmp_path / name)
        return TrainContext(run, _meta(), train, val, settings, seed, 3, data_sha256=data, shared_dir=shared)

    first_context = context("first")
    first = perpose.shared_bank(first_context, config)
    alone = train_bank(RunDir(tmp_path / "alone"), train, val, N_CLASSES, config, seed=0)
    torch.testing.assert_close(first.weight, alone.weight, rtol=0, atol=0)  # sharing changes nothing

    trained = []
    real_train = perpose.train_bank
    monkeypatch.setattr(perpose, "train_bank", lambda *a, **k: (trained.append(1), real_train(*a, **k))[1])
    second_context = context("second")
    second = perpose.shared_bank(second_context, config)
    assert not trained
    torch.testing.assert_close(second.weight, first.weight, rtol=0, atol=0)
    copied = second_context.run.read_metrics()
    assert [r["epoch"] for r in copied] == [r["epoch"] for r in first_context.run.read_metrics()] == [1, 2, 3, 4]
    assert all(r["shared_bank"].startswith("perpose-") for r in copied)

    others = [("o1", "sha2", config, 0), ("o2", "sha", replace(config, l2=0.1), 0), ("o3", "sha", config, 1)]
    for name, data, settings, seed in others:
        perpose.shared_bank(context(name, data, settings, seed), settings)
    assert len(trained) == 3  # another data file, bank setting or seed is another bank
    monte_carlo = replace(config, mc_samples=8)
    perpose.shared_bank(context("mc", settings=monte_carlo), monte_carlo)
    assert len(trained) == 3  # the Monte Carlo settings are not the bank's


def test_reproduce_trains_the_prior_rows_bank_once_per_seed(tmp_path):
    """End to end: lar reproduce of the three prior rows trains one bank; every run holds it,
    bit for bit the bank a lone lar train of the row gets."""
    from tests.conftest import run_cli
    from tests.evalkit import toy_grid

    data = toy_grid(tmp_path / "toy.h5")
    out = tmp_path / "out"
    rows = "transinformation,seqdp,transinformation-seqdp"
    run_cli("reproduce", data, "--methods", rows, "--seeds", "1", "--out", out, "--quiet")
    runs = [RunDir(out / "runs" / "toy" / name / "seed0") for name in rows.split(",")]
    assert len(list((out / "runs" / "toy" / "shared").glob("perpose-*.pt"))) == 1
    assert sum("shared_bank" in run.read_metrics()[0] for run in runs) == 2
    run_cli("train", data, "--method", "seqdp", "--out", tmp_path / "alone", "--quiet")
    alone = RunDir(tmp_path / "alone").load_checkpoint("best")["bank"]
    for run in runs:
        torch.testing.assert_close(run.load_checkpoint("best")["bank"], alone, rtol=0, atol=0)
