"""``--tensorboard``: every epoch's metrics.jsonl record as TensorBoard events, read back equal;
a run that writes them learns bit for bit what one without does; a resumed run's events are its
whole log; lar reproduce and lar tune pass it on; without the package, a one-line error."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.training.loop import starts_per_instance
from tests._train_data import FAST, tiny_benchmark
from tests.conftest import run_cli

SHORT = (*FAST, "max_epochs=3")  # what the neural runs train with here
PER_METHOD = {"active-rnn": SHORT, "look-around": SHORT, "seqdp": ("epochs=2",)}
SMALL = {"max_epochs": 2, "hidden": 16, "batch_size": 8, "val_starts": 2, "min_epoch_episodes": 1}  # a tune trial


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


@pytest.fixture
def read_events():
    """The events of a folder as TensorBoard reads them (all of them: no sampling); the tests
    that use it need the tensorboard package (CI installs it with the test extra)."""
    module = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")

    def read(folder):
        events = module.EventAccumulator(str(folder), size_guidance={"scalars": 0, "histograms": 0})
        events.Reload()
        return events

    return read


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


def _train(data, out, method="active-rnn", *args: str) -> RunDir:
    run_cli("train", data, "--method", method, "--T", "3", "--out", out, "--quiet", *args, *_sets(*PER_METHOD[method]))
    return RunDir(out)


def _expected(records: list[dict]) -> tuple[dict[str, list[tuple[int, float]]], dict[str, list[tuple[int, list]]]]:
    """What the events should hold, from metrics.jsonl: (step, value) per scalar tag, (step,
    counts) per histogram tag."""
    scalars: dict[str, list] = {}
    histograms: dict[str, list] = {}
    for record in records:
        step = record["epoch"]
        for key, value in record.items():
            if key.endswith("move_hist"):
                histograms.setdefault(key, []).append((step, value))
            elif isinstance(value, (int, float)) and key != "epoch":
                scalars.setdefault(key, []).append((step, value))
            elif isinstance(value, list) and all(isinstance(v, (int, float)) for v in value):
                for t, per_step in enumerate(value, start=1):
                    scalars.setdefault(f"{key}/step{t}", []).append((step, per_step))
    return scalars, histograms


def assert_events_are_the_log(events, run: RunDir) -> None:
    """Every scalar and histogram of metrics.jsonl, at its epoch, once, and nothing else
    (TensorBoard keeps scalars as 32-bit floats)."""
    scalars, histograms = _expected(run.read_metrics())
    assert set(events.Tags()["scalars"]) == set(scalars) and set(events.Tags()["histograms"]) == set(histograms)
    for tag, points in scalars.items():
        assert [(e.step, e.value) for e in events.Scalars(tag)] == [(s, float(np.float32(v))) for s, v in points], tag
    for tag, points in histograms.items():
        read = [(e.step, e.histogram_value.bucket) for e in events.Histograms(tag)]
        assert read == [(s, [float(c) for c in counts]) for s, counts in points], tag


@pytest.mark.parametrize("method", sorted(PER_METHOD))
def test_the_events_are_the_metrics_of_every_epoch(data, tmp_path, read_events, method):
    """A recognition run (losses, accuracies, entropy, moves), a look-around run (completion
    errors) and a prior row's per-pose bank: each gets them from the one log they all write."""
    run = _train(data, tmp_path / "run", method, "--tensorboard")
    assert len(run.read_metrics()) == (2 if method == "seqdp" else 3)
    assert_events_are_the_log(read_events(run.tensorboard_path), run)


def test_the_move_histograms_count_every_move_of_the_epoch(data, tmp_path, read_events):
    run = _train(data, tmp_path / "run", "active-rnn", "--tensorboard")
    events = read_events(run.tensorboard_path)
    sizes, moves = open_viewgrid(data).sizes, 3 - 1  # T = 3: two moves an episode
    config = run.read_config()["hparams"]
    train_episodes = sizes["train"] - (sizes["train"] % config["batch_size"] == 1)  # a last batch of one is dropped
    val_episodes = sizes["val"] * starts_per_instance(sizes["val"], config["val_starts"], config["val_episodes"])
    for tag, episodes in (("move_hist", train_episodes), ("val_move_hist", val_episodes)):
        histograms = events.Histograms(tag)
        assert len(histograms) == 3 and all(h.histogram_value.num == episodes * moves for h in histograms), tag


def test_tensorboard_changes_nothing_the_run_learns(data, tmp_path, read_events):
    watched = _train(data, tmp_path / "watched", "active-rnn", "--tensorboard")
    plain = _train(data, tmp_path / "plain")
    assert watched.tensorboard_path.is_dir() and not plain.tensorboard_path.exists()

    def config(run):
        return {k: v for k, v in run.read_config().items() if k != "created"}

    def metrics(run):
        return [{k: v for k, v in r.items() if k != "seconds"} for r in run.read_metrics()]

    assert config(watched) == config(plain) and metrics(watched) == metrics(plain)
    for name in ("best", "last"):
        a, b = watched.load_checkpoint(name)["model"], plain.load_checkpoint(name)["model"]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name


@pytest.mark.parametrize("first_watched", [False, True])
def test_a_resumed_run_writes_its_whole_log_once(data, tmp_path, read_events, first_watched):
    """Stopped after 2 of 4 epochs (with or without --tensorboard), resumed with it: the events
    are the 4 epochs of metrics.jsonl, each once, in the one file of the process that finished."""
    from lar_cli.app import train_run

    pairs = (*FAST, "max_epochs=4")

    def stop(record):
        if record["epoch"] == 2:
            raise RuntimeError("stopped")

    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="stopped"):
        train_run(data, "active-rnn", out, T=3, overrides=pairs, quiet=True, on_epoch=stop, tensorboard=first_watched)
    run_cli(
        "train", data, "--method", "active-rnn", "--T", "3", "--out", out, "--resume", "--tensorboard", *_sets(*pairs)
    )
    run = RunDir(out)
    assert run.is_finished() and [r["epoch"] for r in run.read_metrics()] == [1, 2, 3, 4]
    assert len(list(run.tensorboard_path.iterdir())) == 1
    assert_events_are_the_log(read_events(run.tensorboard_path), run)


def test_reproduce_passes_it_to_every_run(data, tmp_path, read_events, monkeypatch):
    from lar_cli.app import reproduce as rep

    real = rep.train_run  # the runs as reproduce launches them, made short
    monkeypatch.setattr(rep, "train_run", lambda *a, overrides=(), **k: real(*a, overrides=(*overrides, *FAST), **k))
    out = tmp_path / "out"
    run_cli("reproduce", data, "--methods", "single-view", "--seeds", "1", "--out", out, "--tensorboard", "--quiet")
    run = RunDir(out / "runs" / open_viewgrid(data).meta.dataset / "single-view" / "seed0")
    assert_events_are_the_log(read_events(run.tensorboard_path), run)


def test_tune_passes_it_to_every_trial(data, tmp_path, read_events):
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"declared": False, "search": {"lr": {"log": [1e-3, 1e-1]}}, "fixed": SMALL}))
    tune = tmp_path / "tune"
    options = ["--method", "single-view", "--trials", "1", "--space", space, "--out", tune, "--quiet"]
    run_cli("tune", data, *options, "--tensorboard")
    (trial,) = (tune / open_viewgrid(data).meta.dataset / "single-view" / "trials").iterdir()
    assert_events_are_the_log(read_events(RunDir(trial).tensorboard_path), RunDir(trial))


@pytest.mark.parametrize(
    "command",
    [
        ["train", "--method", "active-rnn", "--out"],
        ["reproduce", "--methods", "single-view", "--out"],
        ["tune", "--method", "single-view", "--out"],
    ],
    ids=["train", "reproduce", "tune"],
)
def test_without_the_package_the_flag_is_a_one_line_error(data, tmp_path, monkeypatch, command):
    """Needs no tensorboard: its import is made to fail, as where the package is not installed."""
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # `import` raises ImportError
    out = tmp_path / "out"
    name, *options = command
    result = run_cli(name, data, *options, out, "--tensorboard", expect=2)
    assert result.output.splitlines() == [
        "Error: --tensorboard needs the tensorboard package: pip install 'lar[tensorboard]'"
    ]
    assert not out.exists()  # refused before anything is written
