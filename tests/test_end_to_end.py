"""A user's whole path through the CLI, with real training: prepare -> train -> eval -> show -> reproduce."""

from __future__ import annotations

import json
import shutil

import pytest

from lar_cli.app.reproduce import prepare_builtin_benchmark
from tests.conftest import run_cli

pytestmark = pytest.mark.slow  # every test here prepares panoramas and trains for real (~1 min in all)

# Enough training to be well above chance on the benchmark below, a few seconds per run.
QUICK = ("--set", "max_epochs=10", "--set", "min_epoch_episodes=256", "--set", "hidden=32")
QUICK_OPTIONS = "hidden=32, max_epochs=10, min_epoch_episodes=256"  # how lar eval's rows name them
CHANCE = 100.0 / 3  # three balanced categories
# The paper's own recipe, where the project's defaults differ (docs/training.md says why they do).
PAPER_RECIPE = {"baseline": "majority", "actor_head": "clamp", "detach_target": False}


@pytest.fixture(scope="module")
def builtin(tmp_path_factory):
    """A small built-in benchmark made by the real pipeline (panoramas -> hog view grid).

    24 panoramas per category is about the fewest that generalise: with 12 or 16 per category
    (27 or 36 training scenes) the test accuracy stayed at 24-43 % (chance 33 %) with 3 to 15
    epochs, so no test could tell a learner that learns from one that does not. Benchmark
    version 1: every bound below was measured on it.
    """
    out = tmp_path_factory.mktemp("builtin")
    sun360, _ = prepare_builtin_benchmark(out, categories=3, per_category=24, objects=4, quiet=True, version=1)
    return sun360


def table_rows(table: str) -> dict[str, list[float]]:
    """The accuracy cells of each row of a Markdown results table, by method label."""
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if len(cells) > 2 and cells[1] not in ("method", "---"):
            rows[cells[1]] = [float(c.strip("*").split("±")[0]) for c in cells[2:]]
    return rows


def test_train_eval_show_on_prepared_panoramas(builtin, tmp_path):
    runs = tmp_path / "runs"
    for method in ("single-view", "active-rnn"):
        run_cli("train", builtin, "--method", method, "--out", runs / method, "--T", 3, *QUICK, "--quiet")
        config = json.loads((runs / method / "config.json").read_text())
        assert config["method"] == method and (runs / method / "finished.json").is_file()
    table = run_cli(
        "eval",
        runs / "single-view",
        runs / "active-rnn",
        "--steps",
        "1,3",
        "--table",
        "md",
        "--plot",
        tmp_path / "acc.png",
        "--quiet",
    ).output
    rows = table_rows(table)
    single_view, active = f"Single view (neural net) ({QUICK_OPTIONS})", f"Active RNN ({QUICK_OPTIONS})"
    assert {single_view, f"Random views (average) ({QUICK_OPTIONS})", active} <= set(rows)  # a readout: its run's
    single, _ = rows[single_view]
    active_1, active_3 = rows[active]
    # Measured over 12 training seeds (and 6 more on panoramas of another seed): single view
    # 45-58 %, active RNN after 3 views 52-67 %, 3 views beat 1 by 3-11 points and the single
    # view by 2-18. Chance is 33 %; the bounds leave room for other seeds, and a learner that
    # does not learn, forgets its views or looks badly fails them.
    assert single > CHANCE + 7, table
    assert active_3 > CHANCE + 12, table
    assert active_3 >= active_1 + 1, f"a 3rd view did not help:\n{table}"
    assert active_3 >= single - 3, f"3 views are worse than one:\n{table}"
    assert (tmp_path / "acc.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    run_cli("show", runs / "active-rnn", "--instances", 2, "--out", tmp_path / "views.png")
    assert (tmp_path / "views.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cached = runs / "active-rnn" / "eval.json"
    assert cached.is_file()
    # two runs evaluated at once, in worker processes, fill the same caches with the same table
    again = tmp_path / "again"
    shutil.copytree(runs, again, ignore=shutil.ignore_patterns("eval*.json"))
    parallel = run_cli("eval", again, "--steps", "1,3", "--table", "md", "--jobs", 2, "--quiet").output
    assert table_rows(parallel) == rows
    assert (again / "active-rnn" / "eval.json").is_file() and (
        again / "single-view" / "eval-random-average.json"
    ).is_file()


def test_the_papers_literal_recipe_trains_and_beats_chance(builtin, tmp_path):
    run = tmp_path / "paper"
    sets = [arg for key, value in PAPER_RECIPE.items() for arg in ("--set", f"{key}={str(value).lower()}")]
    run_cli("train", builtin, "--method", "lookahead-active-rnn", "--out", run, "--T", 3, *QUICK, *sets, "--quiet")
    config = json.loads((run / "config.json").read_text())
    assert {key: config["hparams"][key] for key in PAPER_RECIPE} == PAPER_RECIPE
    assert (run / "finished.json").is_file()
    table = run_cli("eval", run, "--steps", "1,3", "--table", "md", "--quiet").output
    # measured over 8 seeds: 49-72 % after 3 views (chance 33 %)
    label = f"Look-ahead active RNN (actor_head=clamp, detach_target=false, {QUICK_OPTIONS})"
    assert table_rows(table)[label][1] > CHANCE + 7, table


def test_train_a_prior_method_through_the_cli(builtin, tmp_path):
    run = tmp_path / "seqdp"
    run_cli("train", builtin, "--method", "seqdp", "--out", run, "--set", "epochs=3", "--quiet")
    out = run_cli("eval", run, "--steps", "1,5", "--table", "md", "--quiet").output
    assert "SeqDP" in out
    bad = run_cli("train", builtin, "--method", "seqdp", "--out", tmp_path / "x", "--set", "mc_samples=0", expect=2)
    assert "mc_samples" in bad.output and "Traceback" not in bad.output


def test_reproduce_trains_for_real_and_resumes(builtin, tmp_path):
    out = tmp_path / "out"
    first = run_cli(
        "reproduce",
        builtin,
        "--seeds",
        2,
        "--methods",
        "chance,transinformation",
        "--out",
        out,
        "--steps",
        "2,5",
        "--quiet",
    )
    assert "Transinformation" in first.output and "Chance" in first.output
    assert "±" in first.output  # two seeds: mean ± standard error
    for name in ("results.md", "results.tex", "accuracy.png", "results.json"):
        assert (out / name).is_file()
    again = run_cli(
        "reproduce", builtin, "--seeds", 2, "--methods", "chance,transinformation", "--out", out, "--steps", "2,5"
    )
    assert "0 runs trained, 4 already finished" in again.output
    assert (out / "results.md").read_text().split("\n", 1)[1] == first.output.split("\n", 1)[1]
