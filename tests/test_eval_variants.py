"""A variant of a method, its runs trained with other options than the method's defaults (``lar
train --set teacher=3``), is a row of its own in ``lar eval``'s table, labelled by those options;
options that tell no variant (threads, another run's path) do not split a row."""

from __future__ import annotations

import json

import pytest

from lar_cli.evaluation.evaluate import run_options
from lar_cli.training.configs import LookAroundConfig, NeuralConfig, PolicyConfig, TransferConfig, variant_text
from tests._train_data import tiny_benchmark
from tests.conftest import run_cli

BUDGET = ("max_epochs=1", "min_epoch_episodes=1")  # a second a run: the numbers do not matter here
DEFAULT = "Active RNN (max_epochs=1, min_epoch_episodes=1)"
TEACHER = "Active RNN (max_epochs=1, min_epoch_episodes=1, teacher=3, teacher_candidates=2)"


def _sets(*pairs: str) -> list[str]:
    return [arg for pair in pairs for arg in ("--set", pair)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Active RNN runs on one file: seed 0 on the budget alone, seed 0 with the teacher too, and
    seed 1 on the budget with other threads (which tell no variant)."""
    folder = tmp_path_factory.mktemp("variants")
    data = tiny_benchmark(folder)
    for name, seed, extra in (
        ("plain", 0, ()),
        ("teacher", 0, ("teacher=3", "teacher_candidates=2")),
        ("threads", 1, ("threads=2",)),
    ):
        out = folder / "runs" / name
        run_cli(
            "train", data, "--method", "active-rnn", "--T", 2, "--seed", seed, "--out", out, *_sets(*BUDGET, *extra)
        )
    return folder / "runs"


def _rows(table: str) -> dict[str, list[str]]:
    """The md table's rows by label: their cells after the group and the label."""
    lines = [line for line in table.splitlines() if line.startswith("|")][2:]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    return {row[1]: row[2:] for row in cells}


def test_two_variants_of_one_method_on_one_file_and_seed_are_two_rows(runs):
    table = run_cli("eval", runs, "--steps", "1,2", "--quiet").output
    rows = _rows(table)
    assert list(rows) == [DEFAULT, TEACHER]  # the defaults' row first
    assert all("±" in cell for cell in rows[DEFAULT])  # seeds 0 and 1: threads=2 split no row
    assert not any("±" in cell for cell in rows[TEACHER])
    assert "- (key=value): runs trained with these options in place of their method's defaults" in table
    cells = json.loads(run_cli("eval", runs, "--steps", "2", "--table", "json", "--quiet").output)
    assert {(c["label"], c["options"], c["n_seeds"]) for c in cells} == {
        (DEFAULT, "max_epochs=1, min_epoch_episodes=1", 2),
        (TEACHER, "max_epochs=1, min_epoch_episodes=1, teacher=3, teacher_candidates=2", 1),
    }


def test_a_cached_result_is_labelled_by_its_runs_config(runs):
    first = run_cli("eval", runs, "--steps", "1,2", "--quiet").output
    cache = runs / "teacher" / "eval.json"
    cached = json.loads(cache.read_text())
    assert "options" not in cached  # read from config.json each time, not from the cache
    cached["label"] = "Active RNN"  # as a result cached before records held options said
    cache.write_text(json.dumps(cached))
    again = run_cli("eval", runs, "--steps", "1,2", "--quiet").output
    assert json.loads(cache.read_text()) == cached  # the cache answered
    assert again.splitlines()[1:] == first.splitlines()[1:]  # the first line: the time it was made


def test_the_options_that_differ_from_the_kinds_defaults_by_key_as_set_takes_them():
    defaults = PolicyConfig.for_kind("sun360").to_dict()
    assert variant_text(PolicyConfig, "sun360", defaults) == ""
    changed = {**defaults, "teacher": 3.0, "optimizer": "adam", "actor_norm": True, "lr": 0.0123456789}
    assert variant_text(PolicyConfig, "sun360", changed) == (
        "actor_norm=true, lr=0.0123456789, optimizer=adam, teacher=3"
    )
    # the germs defaults regularise more: a germs run on them has none, a sun360 run on them has two
    germs = NeuralConfig.for_kind("germs").to_dict()
    assert variant_text(NeuralConfig, "germs", germs) == ""
    assert variant_text(NeuralConfig, "sun360", germs) == "dropout=0.5, view_dropout=0.2"
    # an older run: a key no config has any more is ignored, a key it lacks counts as the default
    assert variant_text(NeuralConfig, "sun360", {"hidden": 64, "retired": 1}) == "hidden=64"
    assert variant_text(LookAroundConfig, "sun360", {"threads": 4}) == ""
    # a reward sidekick is a variant (whichever seed's run it names), and then its weight counts
    assert variant_text(LookAroundConfig, "sun360", {"sidekick_from": "runs/one/seed0"}) == "sidekick_from=RUN"
    with_weight = {"sidekick_from": "runs/one/seed1", "sidekick": 2.0}
    assert variant_text(LookAroundConfig, "sun360", with_weight) == "sidekick=2, sidekick_from=RUN"
    assert variant_text(TransferConfig, "sun360", {"policy_from": "runs/look-around/seed3"}) == ""
    # an option that changes nothing without another: the teacher's candidates without a teacher
    assert variant_text(PolicyConfig, "sun360", {**defaults, "teacher_candidates": 0}) == ""
    taught = {**defaults, "teacher": 3.0, "teacher_candidates": 0}
    assert variant_text(PolicyConfig, "sun360", taught) == "teacher=3, teacher_candidates=0"
    assert variant_text(LookAroundConfig, "sun360", {"sidekick": 2.0}) == ""


def test_run_options_reads_the_method_and_kind_of_a_runs_config():
    config = {"method": "active-rnn", "kind": "germs", "hparams": {"dropout": 0.5, "teacher": 3}}
    assert run_options(config) == "teacher=3"  # dropout=0.5 is the germs default
    assert run_options({"method": "chance", "kind": "sun360", "hparams": {}}) == ""
