"""``lar eval --moves random``: each run's own recogniser shown seeded random moves in place of its
policy, the control that tells whether a policy reads its views; for recognition and look-around."""

from __future__ import annotations

import json

import pytest
import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation import build_table, evaluate_run, evaluate_runs
from lar_cli.evaluation.evaluate import with_random_moves
from lar_cli.evaluation.protocol import Protocol, episodes
from lar_cli.methods import get_method
from tests._train_data import FAST, FAST_OPTIONS, one_row_benchmark, one_row_scenes
from tests.conftest import run_cli

METHODS = {
    "active-rnn": "recognition",
    "random-recurrent": "recognition",
    "chance": "recognition",
    "look-around": "completion",
    "look-around-random": "completion",
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A finished run of each of METHODS (T=2, a few seconds in all), by method name."""
    folder = tmp_path_factory.mktemp("moves")
    data = {"recognition": one_row_benchmark(folder, instances=60), "completion": one_row_scenes(folder, instances=60)}
    sets = [arg for pair in FAST for arg in ("--set", pair)]
    out = {}
    for method, task in METHODS.items():
        out[method] = folder / "runs" / method
        options = sets if method != "chance" else []  # chance has no options
        run_cli("train", data[task], "--method", method, "--T", 2, "--out", out[method], *options, "--quiet")
    return out


@pytest.mark.parametrize("method", ["random-recurrent", "look-around-random"])
def test_a_method_that_moves_at_random_scores_the_same_with_random_moves(runs, method):
    for starts, seed in (("all", 0), (3, 5)):  # seeded random starts draw from the same generator
        own = evaluate_run(runs[method], starts=starts, seed=seed, quiet=True)
        shown = evaluate_run(runs[method], starts=starts, seed=seed, moves="random", quiet=True)
        assert shown["per_step"] == own["per_step"]
        assert (own["moves"], shown["moves"]) == ("policy", "random")
        assert shown["label"] == own["label"] + " (random moves)" and shown["task"] == METHODS[method]
    assert json.loads((runs[method] / "eval.random-moves.json").read_text())["moves"] == "random"


def _rollout_poses(run, seed: int, random_moves: bool) -> torch.Tensor:
    """The poses an active-rnn run's agent visits over the protocol's episodes."""
    config = RunDir(run).read_config()
    grid = open_viewgrid(config["data"], splits=("test",))
    env = ViewGridEnv(grid.load_split("test"), grid.meta)
    method = get_method("active-rnn")
    agent = method.load_agent(RunDir(run))
    if random_moves:
        agent = with_random_moves(agent, method)
    generator = torch.Generator().manual_seed(seed)
    instances, starts = episodes(env, Protocol("all"), generator)
    return agent.rollout(env, instances, starts, 2, True, generator).poses


def test_a_learned_policy_shown_random_moves_is_a_row_of_its_own_fixed_by_the_seed(runs):
    run = runs["active-rnn"]
    policy = _rollout_poses(run, 0, random_moves=False)
    shown = _rollout_poses(run, 0, random_moves=True)
    assert not torch.equal(shown, policy)  # the moves are not the policy's
    assert torch.equal(shown, _rollout_poses(run, 0, random_moves=True))  # the seed fixes them
    assert not torch.equal(shown, _rollout_poses(run, 1, random_moves=True))

    first = evaluate_run(run, steps=(1, 2), seed=3, moves="random", quiet=True)
    (run / "eval.random-moves.json").unlink()
    assert evaluate_run(run, steps=(1, 2), seed=3, moves="random", quiet=True)["per_step"] == first["per_step"]
    own = evaluate_run(run, quiet=True)
    assert first["per_step"][0] == own["per_step"][0]  # the same recogniser sees the same first view
    assert first["key"]["moves"] == "random" and "moves" not in own["key"]

    records = evaluate_runs([run], quiet=True) + evaluate_runs([run], seed=3, moves="random", quiet=True)
    table = build_table(records, (1, 2))
    active = f"Active RNN ({FAST_OPTIONS})"  # the run's options that are not the defaults, then the moves
    assert [label for _, label, _ in table.rows] == [active, f"{active} (random moves)"]
    assert table.row_keys == [("active-rnn", "policy", FAST_OPTIONS), ("active-rnn", "random", FAST_OPTIONS)]
    assert [c.mean for c in table.rows[1][2]] == pytest.approx(first["per_step"])


def test_lar_eval_moves_random_through_the_cli(runs, tmp_path):
    table = run_cli("eval", *runs.values(), "--moves", "random", "--steps", "1,2", "--quiet").output
    assert (
        f"Active RNN ({FAST_OPTIONS}) (random moves)" in table
        and f"Random moves ({FAST_OPTIONS}) (random moves)" in table
    )
    assert (
        f"| Active RNN ({FAST_OPTIONS}) |" not in table and "Chance" not in table
    )  # chance: no recogniser to show moves to
    assert "- (random moves): the run's own recogniser shown seeded random moves" in table
    cells = json.loads(run_cli("eval", runs["active-rnn"], "--moves", "random", "--table", "json", "--quiet").output)
    assert {(c["method"], c["moves"], c["label"]) for c in cells} == {
        ("active-rnn", "random", f"Active RNN ({FAST_OPTIONS}) (random moves)")
    }


def test_a_run_without_a_recogniser_is_refused_in_one_line(runs):
    with pytest.raises(LarError, match="'chance' has no recogniser that can be shown random moves"):
        evaluate_run(runs["chance"], moves="random")
    result = run_cli("eval", runs["chance"], "--moves", "random", expect=2)
    assert result.output.strip().count("\n") == 0 and "none of the runs has a recogniser" in result.output
