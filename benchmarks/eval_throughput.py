"""Throughput of the evaluation protocol: episodes in chunks vs one episode at a time.

Builds an in-memory SUN360-sized test split (12 x 12 grid, 1024-d float16 features) and scores a
linear random-walk agent (random moves, per-class scores summed over the views seen) with the
same protocol twice: chunks of 4096 episodes (what `lar eval` does) and chunks of 1 (the naive
per-episode loop, the baseline, timed on a prefix of the episodes). Prints a table and the ratio.

    PYTHONPATH=$PWD python benchmarks/eval_throughput.py [--instances 200] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks._grids import random_panorama_grid
from lar_cli.data.viewgrid import SplitData
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.protocol import Protocol, accuracy_per_step
from lar_cli.methods.base import Rollout


class RandomWalkLinear:
    def __init__(self, weights: torch.Tensor):
        self.weights = weights

    def rollout(self, env, instances, starts, T, greedy=True, generator=None) -> Rollout:
        cell, scores, log_probs, cells = env.cell(starts), 0.0, [], []
        for t in range(T):
            if t:
                cell = env.move_cells(cell, env.random_moves_cells(instances, cell, generator))
            scores = scores + env.observe_cells(instances, cell) @ self.weights
            log_probs.append(torch.log_softmax(scores, dim=1))
            cells.append(cell)
        return Rollout(torch.stack(log_probs, 1), env.pose(torch.stack(cells, 1)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=200)
    parser.add_argument("--baseline-episodes", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    split, meta = random_panorama_grid(args.instances, 1024, 26, 5)
    rng = np.random.default_rng(1)
    env = ViewGridEnv(split, meta)
    agent = RandomWalkLinear(torch.from_numpy(rng.normal(size=(1024, 26)).astype(np.float32)))
    rows = []
    for label, protocol, limit in (
        ("chunks of 4096 (lar eval)", Protocol("all", chunk=4096), None),
        ("one episode at a time", Protocol("all", chunk=1), args.baseline_episodes),
    ):
        sub = (
            env if limit is None else ViewGridEnv(SplitData(split.feats[:1], split.labs[:1], split.ids[:1]), meta)
        )  # 144 episodes per instance
        began = time.perf_counter()
        if limit is None:
            _, n = accuracy_per_step(agent, sub, 5, protocol, quiet=True)
        else:
            n = 0
            while n < limit:
                n += accuracy_per_step(agent, sub, 5, protocol, quiet=True)[1]
        seconds = time.perf_counter() - began
        rows.append((label, n, seconds, n / seconds))
    print(f"{'protocol':<28}{'episodes':>10}{'seconds':>10}{'episodes/s':>14}")
    for label, n, seconds, rate in rows:
        print(f"{label:<28}{n:>10}{seconds:>10.2f}{rate:>14.0f}")
    print(
        f"speed-up of chunked evaluation over the per-episode loop: {rows[0][3] / rows[1][3]:.0f}x"
        f" (T=5, 35 moves, {args.threads} thread(s))"
    )


if __name__ == "__main__":
    main()
