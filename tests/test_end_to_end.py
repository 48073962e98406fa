"""A user's whole path through the CLI, with real training: prepare -> train -> eval -> show -> reproduce."""

from __future__ import annotations

import json

import pytest

from lar_cli.reproduce import prepare_builtin_benchmark
from tests.conftest import run_cli

QUICK = ("--set", "max_epochs=3", "--set", "min_epoch_episodes=64", "--set", "hidden=32")


@pytest.fixture(scope="module")
def builtin(tmp_path_factory):
    """A tiny built-in benchmark made by the real pipeline (panoramas -> hog view grid)."""
    out = tmp_path_factory.mktemp("builtin")
    sun360, _ = prepare_builtin_benchmark(out, categories=3, per_category=12, objects=4, quiet=True)
    return sun360


def test_train_eval_show_on_prepared_panoramas(builtin, tmp_path):
    runs = tmp_path / "runs"
    for method in ("single-view", "active-rnn"):
        run_cli("train", builtin, "--method", method, "--out", runs / method, "--T", 3, *QUICK, "--quiet")
        config = json.loads((runs / method / "config.json").read_text())
        assert config["method"] == method and (runs / method / "finished.json").is_file()
    table = run_cli("eval", runs / "single-view", runs / "active-rnn", "--steps", "1,3", "--table", "md",
                    "--plot", tmp_path / "acc.png", "--quiet").output  # fmt: skip
    rows = {line.split("|")[2].strip(): line for line in table.splitlines() if line.startswith("|")}
    assert {"Single view (neural net)", "Random views (average)", "Active RNN"} <= set(rows)
    cells = [float(c.strip().strip("*")) for c in rows["Active RNN"].split("|")[3:5]]
    assert all(0.0 <= c <= 100.0 for c in cells)
    assert (tmp_path / "acc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run_cli("show", runs / "active-rnn", "--instances", 2, "--out", tmp_path / "views.png")
    assert (tmp_path / "views.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cached = runs / "active-rnn" / "eval.json"
    assert cached.is_file()


def test_train_a_prior_method_through_the_cli(builtin, tmp_path):
    run = tmp_path / "seqdp"
    run_cli("train", builtin, "--method", "seqdp", "--out", run, "--set", "epochs=3", "--quiet")
    out = run_cli("eval", run, "--steps", "1,5", "--table", "md", "--quiet").output
    assert "SeqDP" in out
    bad = run_cli("train", builtin, "--method", "seqdp", "--out", tmp_path / "x", "--set", "mc_samples=0", expect=2)
    assert "mc_samples" in bad.output and "Traceback" not in bad.output


def test_reproduce_trains_for_real_and_resumes(builtin, tmp_path):
    out = tmp_path / "out"
    first = run_cli("reproduce", builtin, "--seeds", 2, "--methods", "chance,transinformation", "--out", out,
                    "--steps", "2,5", "--quiet")  # fmt: skip
    assert "Transinformation" in first.output and "Chance" in first.output
    assert "±" in first.output  # two seeds: mean ± standard error
    for name in ("results.md", "results.tex", "accuracy.png", "results.json"):
        assert (out / name).is_file()
    again = run_cli("reproduce", builtin, "--seeds", 2, "--methods", "chance,transinformation", "--out", out,
                    "--steps", "2,5")  # fmt: skip
    assert "0 runs trained, 4 already finished" in again.output
    assert (out / "results.md").read_text() .split("\n", 1)[1] == first.output.split("\n", 1)[1]
