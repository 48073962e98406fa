"""The point of the paper in one fast test: a learned policy looks where the answer is."""

from __future__ import annotations

import pytest

from lar_cli.evaluation.evaluate import evaluate_run
from tests._train_data import BUDGET, one_row_benchmark
from tests.conftest import run_cli

T = 2


@pytest.fixture(scope="module")
def one_row(tmp_path_factory):
    return one_row_benchmark(tmp_path_factory.mktemp("one-row"))


def accuracy_at_T(data, method: str, out) -> float:
    """Train ``method`` through the CLI and return its test accuracy (%) after T views."""
    sets = [arg for pair in BUDGET for arg in ("--set", pair)]
    run_cli("train", data, "--method", method, "--T", T, "--seed", 0, "--out", out, *sets, "--quiet")
    return evaluate_run(out, steps=(T,), quiet=True)["per_step"][T - 1]


def test_a_learned_policy_beats_random_moves_where_only_one_row_is_informative(one_row, tmp_path):
    """Random moves find the informative row in 36 % of episodes (about 52 % accuracy with 4
    classes); a policy that has learned to move there from any row gets close to 100 %.

    Measured over 12 (data seed, training seed) pairs at the defaults of steps of 128 episodes:
    the active RNN beat random-recurrent by 31-48 points at T = 2 (86-100 % against 50-56 %).
    """
    active = accuracy_at_T(one_row, "active-rnn", tmp_path / "active")
    random = accuracy_at_T(one_row, "random-recurrent", tmp_path / "random")
    assert active >= 80.0 and active >= random + 25.0, f"active-rnn {active:.1f} %, random-recurrent {random:.1f} %"
