"""What the one-step policy teacher costs: an active-RNN training epoch with and without it.

Builds an in-memory grid of the built-in SUN360-like benchmark's shape (300 training scenes of
12 x 12 views, 388-d features, 35 moves, T = 5) and trains one active RNN at the defaults
(steps of 128 episodes, epochs of 2,048) with ``teacher=0`` (the paper's REINFORCE, the
baseline) and others with ``--teacher`` (default 3), scoring every move (``teacher_candidates``
0) or K of them (``--candidates``), alternating their epochs so all see the same load on a
shared machine. Prints the median seconds per epoch of each and the ratio to the baseline.

    PYTHONPATH=$PWD python benchmarks/teacher_cost.py [--epochs 3] [--teacher 3] [--candidates 0,8] [--threads 1]
"""

from __future__ import annotations

import argparse

import torch

from benchmarks._grids import random_panorama_grid
from benchmarks._timing import alternating_medians, ratio_table, timed
from lar_cli.env import ViewGridEnv
from lar_cli.methods import get_method
from lar_cli.models import ActiveRecognizer
from lar_cli.training.configs import PolicyConfig
from lar_cli.training.loop import build_spec, make_optimizer, train_epoch

RECIPE = get_method("active-rnn").recipe


def trainer(env: ViewGridEnv, teacher: float, candidates: int = 0):
    """One epoch of a fresh active RNN at ``teacher`` and ``candidates``, as a call that returns its seconds."""
    torch.manual_seed(0)
    values = {"teacher": teacher, "teacher_candidates": candidates}
    config = PolicyConfig.for_kind("sun360").with_values(values, "--teacher")
    model = ActiveRecognizer(build_spec(RECIPE, config, env, 5))
    optimizer, generator = make_optimizer(model, config), torch.Generator().manual_seed(0)
    majority = int(torch.bincount(env.labels).argmax())

    return timed(lambda: train_epoch(model, optimizer, env, config, 5, majority, generator))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=300)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--teacher", type=float, default=3.0)
    parser.add_argument("--candidates", default="0,8", help="comma-separated teacher_candidates (0: every move)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split, meta = random_panorama_grid(args.scenes, 388, 10, 5)
    env = ViewGridEnv(split, meta)
    counts = [int(k) for k in args.candidates.split(",")]
    trainers = {"plain": trainer(env, 0.0)} | {f"k{k}": trainer(env, args.teacher, k) for k in counts}
    medians = alternating_medians(trainers, args.epochs)
    print(f"{args.scenes} scenes, {env.n_moves} moves, T = 5, {args.epochs} epochs each, {args.threads} thread(s)\n")
    rows = {"REINFORCE only, teacher=0 (baseline)": medians["plain"]}
    for k in counts:
        scored = "every move" if not 0 < k < env.n_moves else f"{k} moves"
        rows[f"teacher={args.teacher:g}, {scored} scored (teacher_candidates={k})"] = medians[f"k{k}"]
    print(ratio_table("training", rows))


if __name__ == "__main__":
    main()
