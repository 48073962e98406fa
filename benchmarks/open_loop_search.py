"""Time of best-open-loop's table search: branching the last move vs rolling every candidate out.

Builds an in-memory grid of the built-in SUN360-like benchmark's shape (12 x 12 views of
388-d features, 35 moves, T = 5, 100 validation scenes x 16 starts: the episodes a run
searches on) and an untrained open-loop model, then chooses the table twice:
``choose_open_loop`` (the M candidates of a step share the episode up to it, one branched
step scores them all) and the baseline, every candidate rolled out from the start in its own
greedy rollout (``tests/test_heuristics.py``'s reference). Prints both times, the ratio and
whether the two tables agree.

    PYTHONPATH=$PWD python benchmarks/open_loop_search.py [--scenes 100] [--starts 16] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks._grids import random_panorama_grid
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, ModelSpec
from lar_cli.training.open_loop import choose_open_loop
from tests.test_heuristics import rollout_search


def timed(search, *args) -> tuple[float, torch.Tensor]:
    began = time.perf_counter()
    table = search(*args)
    return time.perf_counter() - began, table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--starts", type=int, default=16)
    parser.add_argument("--features", type=int, default=388)
    parser.add_argument("--T", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split, meta = random_panorama_grid(args.scenes, args.features, 10, args.T)
    env = ViewGridEnv(split, meta)
    torch.manual_seed(0)
    spec = ModelSpec(args.features, env.n_moves, 10, 0, args.T, policy="open-loop", open_loop_bins=12)
    model = ActiveRecognizer(spec).eval()
    instances = torch.arange(args.scenes).repeat(args.starts)
    starts = env.random_starts(instances, torch.Generator().manual_seed(1))
    branched_s, branched = timed(choose_open_loop, model, env, instances, starts, args.T)
    rolled_s, rolled = timed(rollout_search, model, env, instances, starts, args.T)
    print(f"{len(instances)} episodes, {env.n_moves} moves, T = {args.T}, {args.threads} thread(s)\n")
    print("| search | seconds | ratio |\n| --- | ---: | ---: |")
    print(f"| every candidate rolled out (baseline) | {rolled_s:.2f} | 1.00x |")
    print(f"| branching the last move (lar) | {branched_s:.2f} | {rolled_s / branched_s:.2f}x |")
    print(f"\nsame table: {torch.equal(branched, rolled)}")


if __name__ == "__main__":
    main()
