"""The training driver and loop: errors, determinism, early stopping (configs: test_configs.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from lar_cli.app import train_run
from lar_cli.app.train import check_T
from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.methods import get_method
from lar_cli.training.configs import dataset_kind
from tests._train_data import FAST, tiny_benchmark


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


def numbers(run: RunDir) -> list[dict]:
    """The metrics without wall-clock seconds (the only field allowed to differ)."""
    return [{k: v for k, v in r.items() if k != "seconds"} for r in run.read_metrics()]


def weights(run: RunDir, name: str = "last") -> dict[str, torch.Tensor]:
    return run.load_checkpoint(name)["model"]


def test_T_beyond_the_grid_is_refused():
    check_T(24, (4, 6))
    with pytest.raises(LarError, match="T=25 is outside 1..24"):
        check_T(25, (4, 6))
    with pytest.raises(LarError, match="T=0"):
        check_T(0, (4, 6))


def test_dataset_kind_from_the_grid(data):
    from lar_cli.data.viewgrid import open_viewgrid

    assert dataset_kind(open_viewgrid(data).meta) == "sun360"


def test_same_seed_same_numbers_other_seed_other_numbers(data, tmp_path):
    a = train_run(data, "active-rnn", tmp_path / "a", seed=3, T=3, overrides=FAST, quiet=True)
    b = train_run(data, "active-rnn", tmp_path / "b", seed=3, T=3, overrides=FAST, quiet=True)
    c = train_run(data, "active-rnn", tmp_path / "c", seed=4, T=3, overrides=FAST, quiet=True)
    assert numbers(a) == numbers(b) and len(numbers(a)) == 4
    assert all(torch.equal(weights(a)[k], weights(b)[k]) for k in weights(a))
    assert numbers(a) != numbers(c)


def test_metrics_show_losses_accuracies_and_the_policy(data, tmp_path):
    T, n_moves, train_instances, val_instances, val_starts = 3, 35, 42, 6, 2
    # 256 episodes an epoch (7 passes over the 42 training instances): enough SGD steps for the
    # trends below. Over 10 seeds the look-ahead loss fell by 17-36 % from the first epoch to
    # the last, the softmax loss by 0.7-0.9 and the training accuracy at T rose by 17-31 points.
    run = train_run(
        data, "lookahead-active-rnn", tmp_path / "r", T=T, quiet=True, overrides=[*FAST, "min_epoch_episodes=256"]
    )
    records = run.read_metrics()
    first, last = records[0], records[-1]
    episodes = train_instances * math.ceil(256 / train_instances)
    for record in records:
        assert len(record["train_acc"]) == T and len(record["val_acc"]) == T
        assert all(0.0 <= a <= 1.0 for a in record["train_acc"] + record["val_acc"])
        # one entropy per chosen move, of a distribution over the 35 moves
        assert len(record["policy_entropy"]) == T - 1
        assert all(0.0 < h <= math.log(n_moves) for h in record["policy_entropy"])
        # every sampled training move and every greedy validation move is counted once
        assert len(record["move_hist"]) == n_moves and sum(record["move_hist"]) == episodes * (T - 1)
        assert sum(record["val_move_hist"]) == val_instances * val_starts * (T - 1)
        # a cosine distance is in [0, 2], summed over the T - 1 forecasts
        assert 0.0 <= record["lookahead"] <= 2.0 * (T - 1)
        assert record["softmax"] > 0
    assert last["lookahead"] < 0.9 * first["lookahead"]
    assert last["softmax"] < first["softmax"] - 0.3
    assert last["train_acc"][-1] > first["train_acc"][-1] + 0.08
    config = json.loads(run.config_path.read_text())
    assert config["hparams"]["lambda"] == 1.5 and config["kind"] == "sun360"
    summary = json.loads(run.finished_path.read_text())
    assert summary["epochs"] == 4 and summary["best_val_acc"] == max(
        (r["val_acc"] for r in records), key=lambda v: v[-1]
    )


def test_early_stopping_stops_when_validation_stalls(data, tmp_path):
    # lr 0: the weights never change, so validation never improves after the first epoch
    run = train_run(
        data,
        "random-recurrent",
        tmp_path / "r",
        T=2,
        quiet=True,
        overrides=[*FAST, "max_epochs=20", "patience=2", "lr=0"],
    )
    assert len(run.read_metrics()) == 3
    assert run.load_checkpoint("best")["epoch"] == 1


def test_the_optimizer_keeps_momentum_across_epochs(data, tmp_path):
    run = train_run(data, "single-view", tmp_path / "r", T=2, quiet=True, overrides=FAST)
    state = run.load_checkpoint("last")["optimizer"]["state"]
    assert state and all("momentum_buffer" in s for s in state.values())


def test_actor_lr_scales_only_the_actors_step(data, tmp_path):
    # One SGD step (a batch holds all 42 training instances) from the same initial weights and
    # episodes: the actor's weights move actor_lr times as far as with the single rate, and
    # every other weight exactly as far.
    def one_step(name: str, *options: str) -> dict[str, torch.Tensor]:
        overrides = [*FAST, "max_epochs=1", "batch_size=64", *options]
        return weights(train_run(data, "active-rnn", tmp_path / name, T=3, quiet=True, overrides=overrides))

    init, one, tenth = one_step("init", "lr=0"), one_step("one"), one_step("tenth", "actor_lr=0.1")
    actor = [n for n in init if n.startswith("actor.")]
    assert actor and all(not torch.equal(one[n], init[n]) for n in actor)
    for name in init:
        if name in actor:
            torch.testing.assert_close(tenth[name] - init[name], 0.1 * (one[name] - init[name]), rtol=1e-4, atol=1e-7)
        else:
            torch.testing.assert_close(tenth[name], one[name])


def test_readout_methods_are_not_trained(data, tmp_path):
    with pytest.raises(LarError, match="train 'single-view'"):
        train_run(data, "random-average", tmp_path / "r")


def test_random_average_reads_the_single_view_run(data, tmp_path):
    from lar_cli.data.viewgrid import open_viewgrid
    from lar_cli.env import ViewGridEnv

    run = train_run(data, "single-view", tmp_path / "r", T=3, quiet=True, overrides=FAST)
    grid = open_viewgrid(data)
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    inst = torch.arange(env.n_instances)
    starts = env.random_starts(inst, torch.Generator().manual_seed(0))
    single = get_method("single-view").load_agent(run).rollout(env, inst, starts, 3)
    average = get_method("random-average").load_agent(run).rollout(env, inst, starts, 3)
    assert (single.poses == starts[:, None]).all()  # the single view never moves
    assert not (average.poses[:, 1:] == starts[:, None]).all()  # the average looks around
    torch.testing.assert_close(single.log_probs[:, 0], average.log_probs[:, 0])


def test_a_small_dataset_gets_several_shuffled_passes_per_epoch():
    from lar_cli.training.loop import epoch_order

    order = epoch_order(42, 100, torch.Generator().manual_seed(0), "cpu")
    assert len(order) == 126  # three passes: the fewest that reach 100 episodes
    for k in range(3):
        assert sorted(order[42 * k : 42 * (k + 1)].tolist()) == list(range(42))
    assert len(epoch_order(500, 100, torch.Generator().manual_seed(0), "cpu")) == 500


def test_a_large_validation_split_gets_fewer_starts_per_instance():
    from lar_cli.training.loop import starts_per_instance

    assert starts_per_instance(20, 16, 4096) == 16  # the built-in benchmark: every start asked for
    assert starts_per_instance(899, 16, 4096) == 4  # SUN360's validation split: 3596 episodes
    assert starts_per_instance(9000, 16, 4096) == 1  # never none


def test_the_validation_budget_sets_the_episodes_each_epoch_is_judged_on(data, tmp_path):
    # 6 validation instances: a budget of 7 episodes leaves one start each, of 1000 the 2 asked for
    for budget, starts in ((7, 1), (1000, 2)):
        run = train_run(
            data,
            "random-recurrent",
            tmp_path / str(budget),
            T=3,
            quiet=True,
            overrides=[*FAST, f"val_episodes={budget}"],
        )
        assert all(sum(r["val_move_hist"]) == 6 * starts * 2 for r in run.read_metrics())


def test_views_are_standardised_with_the_training_statistics_of_existing_views():
    from lar_cli.data.statistics import view_statistics
    from lar_cli.data.viewgrid import SplitData

    rng = np.random.default_rng(0)
    feats = (rng.normal(3.0, 0.5, size=(20, 2, 3, 4))).astype(np.float16)
    valid = np.ones((20, 2, 3), dtype=bool)
    valid[:, 0, 0] = False
    feats[:, 0, 0] = 1000.0  # a missing view's placeholder must not count
    split = SplitData(feats, np.zeros(20, dtype=np.int64), [""] * 20, valid=valid)
    mean, std = view_statistics(split)
    kept = feats.astype(np.float64)[valid]
    np.testing.assert_allclose(mean.numpy(), kept.mean(0), rtol=1e-5)
    np.testing.assert_allclose(std.numpy(), kept.std(0), rtol=1e-4)
    for rows in (1, 7):  # the blocks bound memory and do not change the answer
        torch.testing.assert_close(view_statistics(split, rows=rows), (mean, std))


def test_view_statistics_keep_a_small_spread_on_a_large_offset():
    """Sums about a reference: a std of 1e-2 on a mean of 1e4 survives float32 blocks."""
    from lar_cli.data.statistics import view_statistics
    from lar_cli.data.viewgrid import SplitData

    rng = np.random.default_rng(1)
    feats = (1e4 + rng.normal(0.0, 1e-2, size=(50, 2, 3, 4))).astype(np.float32)
    before = feats.copy()
    mean, std = view_statistics(SplitData(feats, np.zeros(50, dtype=np.int64), [""] * 50), rows=16)
    np.testing.assert_array_equal(feats, before)  # the split is read, never shifted in place
    np.testing.assert_allclose(mean.numpy(), feats.astype(np.float64).reshape(-1, 4).mean(0), rtol=1e-7)
    np.testing.assert_allclose(std.numpy(), feats.astype(np.float64).reshape(-1, 4).std(0), rtol=1e-3)


def test_training_does_not_depend_on_the_scale_of_the_features(data, tmp_path):
    """HOG cells (~0.1) and CNN pools (~1) train alike: the sensor standardises its input."""
    from lar_cli.data.viewgrid import open_viewgrid, write_viewgrid

    grid = open_viewgrid(data)
    scaled = tmp_path / "scaled.h5"
    splits = {}
    for name in ("train", "val", "test"):
        split = grid.load_split(name)
        split.feats = (split.feats.astype(np.float32) * 4.0).astype(np.float16)  # exact in float16
        splits[name] = split
    write_viewgrid(scaled, grid.meta, splits)
    a = train_run(data, "random-recurrent", tmp_path / "a", seed=1, T=3, overrides=FAST, quiet=True)
    b = train_run(scaled, "random-recurrent", tmp_path / "b", seed=1, T=3, overrides=FAST, quiet=True)
    acc_a = np.array([r["val_acc"] for r in a.read_metrics()])
    acc_b = np.array([r["val_acc"] for r in b.read_metrics()])
    np.testing.assert_allclose(acc_a, acc_b, atol=1e-6)
