"""Typed method configs: defaults, parsing by type, one-line errors, --config files, docs tables."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import pytest

from lar_cli.app.docs import documents
from lar_cli.app.train import resolve_config
from lar_cli.core.errors import LarError
from lar_cli.methods import config_families, get_method, method_names
from lar_cli.methods.neural import NeuralMethod
from lar_cli.training.configs import (
    LookaheadConfig,
    MemoryConfig,
    NeuralConfig,
    PolicyConfig,
    refresh_tables,
)
from lar_cli.training.loop import Recipe
from tests._train_data import FAST, tiny_benchmark
from tests.conftest import REPO, run_cli

BASE = {
    "hidden": 256,
    "motion_dim": 16,
    "dropout": 0.0,
    "view_dropout": 0.0,
    "optimizer": "sgd",
    "lr": 1.4e-2,
    "momentum": 0.9,
    "weight_decay": 5e-3,
    "batch_size": 128,
    "max_epochs": 60,
    "min_epoch_episodes": 2048,
    "standardise": True,
    "patience": 6,
    "val_starts": 16,
    "val_episodes": 4096,
    "threads": 1,
}
POLICY = {
    "actor_head": "softmax",
    "actor_norm": False,
    "actor_lr": 1.0,
    "proprio": True,
    "policy_clip": 10.0,
    "reward_scale": 1.0,
    "entropy": 0.0,
    "teacher": 0.0,
    "teacher_candidates": 12,
    "baseline": "majority",
}


def _defaults(method: str, kind: str = "sun360") -> dict:
    return get_method(method).config_class.for_kind(kind).to_dict()


def test_every_method_keeps_its_documented_defaults():
    assert _defaults("chance") == {}
    assert _defaults("single-view") == BASE
    assert _defaults("random-recurrent") == {**BASE, "cell": "rnn"}
    assert _defaults("active-rnn") == {**BASE, "cell": "rnn", **POLICY}
    assert _defaults("lookahead-active-rnn") == {**BASE, "cell": "rnn", **POLICY, "lambda": 1.5, "detach_target": True}
    assert _defaults("active-rnn", "germs") == {**_defaults("active-rnn"), "dropout": 0.5, "view_dropout": 0.2}
    prior = {
        "lr": 1e-3,
        "l2": 1e-3,
        "epochs": 30,
        "patience": 5,
        "batch_size": 128,
        "mc_samples": 32,
        "mc_pool_per_class": 100,
        "mc_chunk": 256,
    }
    assert all(_defaults(m, kind) == prior for m in ("transinformation", "seqdp") for kind in ("sun360", "germs"))


def test_a_recipe_is_a_methods_options_and_its_networks_parts():
    """The config a recipe names is the method's config_class, and its family the parts."""
    for name in method_names():
        impl = get_method(name)
        if impl.recipe is not None:
            assert impl.config_class is impl.recipe.config, name
    assert (Recipe(NeuralConfig, moves="random").memory, Recipe(MemoryConfig, moves="random").memory) == (False, True)
    assert (Recipe(PolicyConfig).policy, Recipe(PolicyConfig).lookahead) == ("learned", False)
    assert (Recipe(LookaheadConfig).policy, Recipe(LookaheadConfig).lookahead) == ("learned", True)
    assert Recipe(MemoryConfig, moves="large-moves").policy == "large-moves"


@pytest.mark.parametrize("config, moves", [(PolicyConfig, "random"), (MemoryConfig, None)])
def test_a_recipe_learns_its_moves_exactly_when_its_config_has_an_actor(config, moves):
    with pytest.raises(ValueError, match="a config with an actor's options learns its moves, one without names them"):
        Recipe(config, moves=moves)


def test_a_method_with_a_recipe_declares_no_other_options():
    with pytest.raises(TypeError, match="its options are its recipe's config; declare them once"):
        type("Twice", (NeuralMethod,), {"recipe": Recipe(PolicyConfig), "config_class": LookaheadConfig})


def test_values_are_parsed_by_the_option_type():
    config = LookaheadConfig().with_values(
        {
            "proprio": "no",
            "actor_norm": "0",
            "standardise": "YES",
            "batch_size": "4.0",
            "lr": "1e-2",
            "cell": " lstm",
            "lambda": "2",
        },
        "--set",
    )
    assert (config.proprio, config.actor_norm, config.standardise) == (False, False, True)
    assert config.batch_size == 4 and isinstance(config.batch_size, int) and config.lr == 0.01
    assert config.cell == "lstm" and config.lam == 2.0 and config.to_dict()["lambda"] == 2.0
    json_values = LookaheadConfig().with_values({"proprio": False, "hidden": 8, "lr": 1, "lambda": 0}, "f.json")
    assert json_values.proprio is False and json_values.hidden == 8 and json_values.lr == 1.0
    assert isinstance(json_values.lr, float)  # stored in config.json as 1.0, as the default's type


@pytest.mark.parametrize(
    "values, message",
    [
        ({"batch_size": "2.5"}, "batch_size='2.5' (expected an integer)"),
        ({"lr": "abc"}, "lr='abc' (expected a number)"),
        ({"lr": "nan"}, "lr='nan' (expected a finite number)"),
        ({"proprio": "maybe"}, "proprio='maybe' (expected true or false)"),
        ({"hidden": True}, "hidden=True (expected an integer)"),  # a JSON true is not a width
        ({"cell": 3}, "cell=3 (expected a string)"),
        ({"baseline": "mean"}, "baseline='mean' (choose from majority, batch)"),
        ({"batch_size": "1"}, "batch_size=1 (must be >= 2; BatchNorm needs at least 2 episodes per batch)"),
        ({"lambda": "-1"}, "lambda=-1.0 (must be >= 0)"),
    ],
)
def test_a_bad_value_says_what_was_expected(values, message):
    with pytest.raises(LarError) as caught:
        LookaheadConfig().with_values(values, "--set")
    assert str(caught.value) == f"--set: bad option {message}"


def test_every_bad_value_is_listed_in_one_line():
    with pytest.raises(LarError) as caught:
        PolicyConfig().with_values({"lr": "abc", "hidden": "0", "dropout": "1", "actor_head": "max"}, "--set")
    assert str(caught.value) == (
        "--set: bad option hidden=0 (must be > 0), dropout=1.0 (must be in [0, 1)), lr='abc' (expected a number),"
        " actor_head='max' (choose from softmax, clamp)"
    )
    with pytest.raises(LarError, match=r"^bad option max_epochs=0 \(must be > 0\)$"):
        NeuralConfig(max_epochs=0)  # built in code, checked the same way


def test_unknown_keys_are_listed_with_the_valid_ones():
    with pytest.raises(LarError) as caught:
        MemoryConfig().with_values({"lrr": "1", "lambda": "1"}, "--set")
    valid = ", ".join(sorted(MemoryConfig.keys()))
    assert str(caught.value) == f"--set: unknown config keys 'lrr', 'lambda' (valid keys: {valid})"
    with pytest.raises(LarError, match="unknown config key 'lam' "):  # lambda is the one user-facing key
        LookaheadConfig().with_values({"lam": "1"}, "--set")
    with pytest.raises(LarError, match=r"unknown config key 'lr' \(this method has no options\)"):
        get_method("chance").config_class().with_values({"lr": "1"}, "--set")


def test_resolution_order_defaults_then_file_then_set(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"lr": 0.5, "batch_size": 8, "cell": "lstm"}))
    got = resolve_config(MemoryConfig(), path, ["batch_size=4", "standardise=false"])
    assert (got.lr, got.batch_size, got.cell, got.standardise) == (0.5, 4, "lstm", False)
    run_config = tmp_path / "config.json"  # a run's config.json is read through its "hparams"
    run_config.write_text(json.dumps({"method": "active-rnn", "seed": 1, "hparams": got.to_dict()}))
    assert resolve_config(MemoryConfig(), run_config, []) == got
    with pytest.raises(LarError, match="expected key=value"):
        resolve_config(MemoryConfig(), None, ["lr"])


@pytest.mark.parametrize(
    "content, message",
    [
        ({"nope": 1}, "c.json: unknown config key 'nope' (valid keys: "),
        ({"hidden": 2.5}, "c.json: bad option hidden=2.5 (expected an integer)"),
        ([1, 2], "c.json: must hold a JSON object of key: value pairs"),
    ],
)
def test_a_bad_config_file_is_named(tmp_path, content, message):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(content))
    with pytest.raises(LarError) as caught:
        resolve_config(NeuralConfig(), path, [])
    assert str(caught.value).startswith(f"{tmp_path}/{message}")


def test_every_option_has_a_one_line_meaning():
    for cls in config_families().values():
        for f in fields(cls):
            assert f.metadata["help"] and "\n" not in f.metadata["help"], f.name


def test_every_config_family_is_documented():
    docs = "".join(path.read_text(encoding="utf-8") for path in documents(REPO))
    assert all(f"<!-- options: {name} -->" in docs for name in config_families())


def test_the_families_are_the_classes_the_methods_options_are_made_of():
    """Every class with options of its own in a method's config, and no other (FineTuneConfig
    adds none: PolicyConfig's and TransferConfig's tables hold its options)."""
    assert set(config_families()) == {
        "NeuralConfig",
        "MemoryConfig",
        "ActorConfig",
        "PolicyConfig",
        "LookaheadConfig",
        "TransferConfig",
        "CompletionConfig",
        "LookAroundConfig",
        "PriorConfig",
    }


def test_an_out_of_date_options_table_is_rewritten():
    current = refresh_tables("<!-- options: CompletionConfig -->\n\n", config_families())
    stale = current.replace("| 32 |", "| 16 |")
    assert stale != current and refresh_tables(stale, config_families()) == current


# ---------------------------------------------------------------------------------- through the CLI


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return tiny_benchmark(tmp_path_factory.mktemp("data"))


def test_a_bad_set_value_exits_2_with_one_line(data, tmp_path):
    result = run_cli("train", data, "--method", "active-rnn", "--set", "lr=abc", "--out", tmp_path / "r", expect=2)
    assert result.output.strip() == "Error: --set: bad option lr='abc' (expected a number)"
    assert not (tmp_path / "r").exists()


def test_a_bad_config_file_key_exits_2_naming_the_file(data, tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"hiden": 8}))
    result = run_cli("train", data, "--method", "single-view", "--config", path, "--out", tmp_path / "r", expect=2)
    assert f"{path}: unknown config key 'hiden' (did you mean 'hidden'?) (valid keys: batch_size," in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_a_runs_config_json_trains_the_same_options_again(data, tmp_path):
    sets = [a for s in (*FAST, "max_epochs=1", "lambda=0.5") for a in ("--set", s)]
    run_cli("train", data, "--method", "lookahead-active-rnn", "--T", "2", "--out", tmp_path / "a", *sets)
    first = json.loads((tmp_path / "a" / "config.json").read_text())
    run_cli(
        "train",
        data,
        "--method",
        "lookahead-active-rnn",
        "--T",
        "2",
        "--out",
        tmp_path / "b",
        "--config",
        tmp_path / "a" / "config.json",
    )
    assert json.loads((tmp_path / "b" / "config.json").read_text())["hparams"] == first["hparams"]
    assert first["hparams"]["lambda"] == 0.5


def test_list_options_prints_the_methods_keys_and_defaults(data):
    out = run_cli("train", data, "--method", "active-rnn", "--list-options").output
    lines = out.splitlines()
    assert lines[0] == "active-rnn options (--set key=value) and their defaults for a sun360 file:"
    keys = [line.split()[0] for line in lines[1:]]
    assert keys == PolicyConfig.keys()
    baseline = next(line for line in lines if line.startswith("baseline "))
    assert baseline.split()[1:5] == ["majority", "or", "batch", "majority"]  # type, then the default
    assert run_cli("train", data, "--method", "chance", "--list-options").output == "chance has no options\n"


def test_resume_compares_the_resolved_options_not_their_spelling(data, tmp_path):
    out = tmp_path / "r"
    sets = [a for s in (*FAST, "max_epochs=1") for a in ("--set", s)]
    run_cli("train", data, "--method", "single-view", "--out", out, *sets, "--set", "lr=0.014")
    # the same values written differently (the default lr, a bool as "yes") resume
    run_cli("train", data, "--method", "single-view", "--out", out, *sets, "--set", "standardise=yes", "--resume")
    changed = run_cli(
        "train", data, "--method", "single-view", "--out", out, *sets, "--set", "lr=0.5", "--resume", expect=2
    )
    assert "cannot resume: hparams changed" in changed.output
