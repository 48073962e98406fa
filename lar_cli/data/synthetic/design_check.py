"""Is the benchmark shaped so that looking well matters? Measured with one simple classifier.

The benchmark's claims (docs/benchmark.md) are about the views, not about any method: every view
together names the category, one view or one elevation row does not, and a policy that follows
what it sees (the oracle) beats the best fixed sweep. Each is measured the same way: ridge
regression to one-hot labels on the mean of the views an episode saw, trained on the training
split's episodes of a policy and scored on the test split's, so that no learned model's quirks
enter. The tests assert these properties on a small file; ``benchmarks/design_check.py`` prints
the figures over seeds for the documentation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lar_cli.data.synthetic.features_only import synthetic_scenes
from lar_cli.data.synthetic.oracle import landing_cells, oracle_tours
from lar_cli.data.viewgrid import open_viewgrid

ROWS = 12  # elevation rows of the benchmark's grid
STARTS = np.arange(ROWS) * 12 + (np.arange(ROWS) * 5) % 12
"""One start per elevation row, at azimuths spread over the circle (scenes have no preferred
azimuth)."""


@dataclass
class Bench:
    """A features-only file loaded for measuring: (N, cells, F) views and labels per split."""

    meta: object
    views: dict[str, np.ndarray]
    labels: dict[str, np.ndarray]

    def score(self, tours: dict[str, np.ndarray]) -> float:
        """Test accuracy of the ridge classifier on pooled views, trained on the train tours;
        ``tours[split]`` is (N, S, T) cells: S episodes of T views per instance."""
        train = self.pooled("train", tours["train"])
        weights = ridge(train.reshape(-1, train.shape[-1]), np.repeat(self.labels["train"], train.shape[1]))
        return float((self.predict(weights, "test", tours["test"]) == self.labels["test"][:, None]).mean())

    def pooled(self, split: str, cells: np.ndarray) -> np.ndarray:
        """(N, S, F): the mean of each episode's views."""
        return self.views[split][np.arange(len(cells))[:, None, None], cells].mean(axis=2)

    def predict(self, weights: np.ndarray, split: str, cells: np.ndarray) -> np.ndarray:
        """(N, S): the class the ridge ``weights`` give each episode's pooled views."""
        x = self.pooled(split, cells)
        return (
            (np.c_[x.reshape(-1, x.shape[-1]), np.ones(x.shape[0] * x.shape[1])] @ weights)
            .argmax(1)
            .reshape(x.shape[:2])
        )

    def fixed(self, cells: np.ndarray) -> dict[str, np.ndarray]:
        """The same (S, T) cells for every instance of every split."""
        return {s: np.broadcast_to(cells, (len(y), *cells.shape)) for s, y in self.labels.items()}


def ridge(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Ridge regression (lambda 1, with a bias) to one-hot labels. The products go through
    torch: numpy's OpenBLAS threads, fighting over a busy machine's cores, were 25x slower."""
    x = torch.from_numpy(np.c_[x.astype(np.float32), np.ones(len(x), dtype=np.float32)])
    one_hot = torch.nn.functional.one_hot(torch.from_numpy(y), int(y.max()) + 1).float()
    gram = (x.T @ x).double() + torch.eye(x.shape[1], dtype=torch.float64)
    return torch.linalg.solve(gram, (x.T @ one_hot).double()).numpy()


def load_bench(path: str | Path) -> Bench:
    """Every split of a features-only file, in memory as float32."""
    grid = open_viewgrid(path)
    splits = {s: grid.load_split(s) for s in ("train", "val", "test")}
    views = {s: d.feats.reshape(len(d.labs), -1, d.feats.shape[-1]).astype(np.float32) for s, d in splits.items()}
    return Bench(grid.meta, views, {s: d.labs for s, d in splits.items()})


def all_views(bench: Bench) -> float:
    """Every view of the grid pooled."""
    return bench.score(bench.fixed(np.arange(bench.views["train"].shape[1])[None, :]))


def random_views(bench: Bench, rng: np.random.Generator, episodes: int) -> float:
    """One view at a random cell, ``episodes`` of them per instance."""
    cells = bench.views["train"].shape[1]
    return bench.score({s: rng.integers(0, cells, size=(len(y), episodes, 1)) for s, y in bench.labels.items()})


def one_cell(bench: Bench, cell: int) -> float:
    """The view at one fixed cell."""
    return bench.score(bench.fixed(np.array([[cell]])))


def elevation_row(bench: Bench, row: int) -> float:
    """The 12 views of one elevation row pooled."""
    return bench.score(bench.fixed(row * 12 + np.arange(12)[None, :]))


def oracle(bench: Bench, steps: int) -> float:
    """The oracle's tours of ``steps`` views from every start of :data:`STARTS`."""
    _, layouts = synthetic_scenes(bench.meta)
    tours = {
        split: oracle_tours(
            layouts[split],
            bench.meta.grid,
            bench.meta.motions,
            np.repeat(np.arange(len(y)), len(STARTS)),
            np.tile(STARTS, len(y)),
            steps,
        ).reshape(len(y), len(STARTS), steps)
        for split, y in bench.labels.items()
    }
    return bench.score(tours)


def best_open_loop(bench: Bench, steps: int) -> float:
    """The best fixed move per step and start row (:func:`best_open_loop_plan`, chosen on
    validation), scored from every start of :data:`STARTS`."""
    plan = best_open_loop_plan(bench, steps)
    return bench.score({s: open_loop_tours(bench, plan, len(y)) for s, y in bench.labels.items()})


def open_loop_tours(bench: Bench, plan: np.ndarray, n: int) -> np.ndarray:
    """(n, S, T) cells of every start of :data:`STARTS` under ``plan`` (start row, step) -> move."""
    landing = landing_cells(bench.meta.grid, bench.meta.motions)
    cells = [np.tile(STARTS, (n, 1))]
    for step in range(plan.shape[1]):
        cells.append(landing[cells[-1], plan[STARTS // 12, step][None, :]])
    return np.stack(cells, axis=2)


def best_open_loop_plan(bench: Bench, steps: int) -> np.ndarray:
    """(rows, steps - 1) moves chosen greedily step by step: at each step, for each start row,
    the move whose episodes the classifier (trained on the train split's) gets most often right
    on validation."""
    landing = landing_cells(bench.meta.grid, bench.meta.motions)
    rows = STARTS // 12
    plan = np.zeros((ROWS, steps - 1), dtype=np.int64)
    at = {s: np.tile(STARTS, (len(bench.labels[s]), 1)) for s in ("train", "val")}
    seen = {s: bench.views[s][np.arange(len(c))[:, None], c] for s, c in at.items()}  # sums of views so far
    for step in range(steps - 1):
        right = np.zeros((len(bench.meta.motions), ROWS))
        for move in range(len(bench.meta.motions)):
            pooled = {s: seen[s] + bench.views[s][np.arange(len(c))[:, None], landing[c, move]] for s, c in at.items()}
            flat = {s: x.reshape(-1, x.shape[-1]) for s, x in pooled.items()}
            weights = ridge(flat["train"], np.repeat(bench.labels["train"], len(STARTS)))
            guess = (np.c_[flat["val"], np.ones(len(flat["val"]))] @ weights).argmax(1).reshape(-1, len(STARTS))
            ok = (guess == bench.labels["val"][:, None]).mean(axis=0)
            right[move] = np.bincount(rows, ok, ROWS) / np.bincount(rows, minlength=ROWS)
        plan[:, step] = right.argmax(axis=0)
        for s, c in at.items():
            at[s] = landing[c, plan[rows, step][None, :]]
            seen[s] = seen[s] + bench.views[s][np.arange(len(c))[:, None], at[s]]
    return plan


def design_measures(bench: Bench, rng: np.random.Generator) -> dict[str, float]:
    """Every figure of docs/benchmark.md's design check, by name: what the views tell pooled
    (every view, one random view, the best single cell, the best elevation row) and what a
    policy's tours tell (the oracle's and the best open-loop sweep's, at T = 3 and 5)."""
    cells = bench.views["train"].shape[1]
    return {
        "every view": all_views(bench),
        "one random view": random_views(bench, rng, 10),
        "one fixed cell, the best": max(one_cell(bench, c) for c in range(cells)),
        "the 12 views of one elevation row, the best": max(elevation_row(bench, r) for r in range(ROWS)),
        "oracle, T = 3": oracle(bench, 3),
        "oracle, T = 5": oracle(bench, 5),
        "best open-loop sweep, T = 3": best_open_loop(bench, 3),
        "best open-loop sweep, T = 5": best_open_loop(bench, 5),
    }
