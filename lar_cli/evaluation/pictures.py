"""Pictures of what a trained policy looked at: for a few test instances, the view chosen at each
step, where it lies on the pose grid, and the label believed after it (the paper's figure of
selected views); for a look-around run, the error each view leaves and, where it completes pixels,
the grid it completed beside the truth. Thumbnails come from the data file's ``/{split}/views``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lar_cli import __version__
from lar_cli.core.devices import resolve_device
from lar_cli.core.errors import LarError, file_error
from lar_cli.core.provenance import atomic_path, utc_now
from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.evaluation.evaluate import check_applies, load_test, method_reading, run_config, run_data_path
from lar_cli.evaluation.plots import pyplot

UNLABELLED = "unlabelled"  # the truth of an episode whose class nobody gave: its beliefs are drawn black


def pick_instances(n_total: int, n: int, seed: int) -> np.ndarray:
    """``n`` distinct test instances drawn with ``seed``, sorted (all of them when fewer)."""
    if n < 1:
        raise LarError(f"--instances must be at least 1, not {n}")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_total, size=min(n, n_total), replace=False))


def _grid_panel(ax: Any, shape: tuple[int, int], path: np.ndarray, step: int, valid: np.ndarray | None) -> None:
    """The pose grid with the views seen so far outlined and the current one filled."""
    n_elev, n_azim = shape
    canvas = np.full((n_elev, n_azim, 3), 0.93)
    if valid is not None:
        canvas[~valid] = 0.55  # views that do not exist
    for e, a in path[:step]:
        canvas[e, a] = (0.62, 0.78, 0.95)
    e, a = path[step]
    canvas[e, a] = (0.85, 0.2, 0.1)
    ax.imshow(canvas, origin="lower", interpolation="nearest", aspect="equal")
    ax.set_xticks(np.arange(-0.5, n_azim, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, n_elev, 1), minor=True)
    ax.grid(which="minor", color="white", linewidth=0.6)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)


@dataclass
class Episodes:
    """What a picture shows: per drawn instance, the pose, view and believed label of each step."""

    title: str
    instances: np.ndarray  # (N,) test indices
    ids: list[str]
    truths: list[str]  # class names, or UNLABELLED
    poses: np.ndarray  # (N, T, 2)
    beliefs: list[list[str]]  # (N, T) class names; a look-around run: the completion error after each step
    views: np.ndarray  # (N, T, h, w, 3) the thumbnail seen at each step
    grid_shape: tuple[int, int]
    valid: np.ndarray | None  # (N, n_elev, n_azim) or None
    # a look-around run that completes pixels: the grid after the last step (seen views pasted
    # in) and the true grid, (N, n_elev, n_azim, h, w, 3) uint8; None otherwise
    completed: np.ndarray | None = None
    truth_grid: np.ndarray | None = None


def chosen_views(
    run_dir: str | Path,
    instances: int = 4,
    seed: int = 0,
    device: str = "cpu",
    method: str | None = None,
    data: str | Path | None = None,
) -> Episodes:
    """Greedy episodes of a few seeded test instances from seeded random valid starts, of the
    run's method or of ``method``, a readout of it (e.g. the oracle's moves on a random-recurrent
    run); ``data`` is the run's data file where it has moved (checked by its sha256)."""
    run = RunDir(run_dir)
    config = run_config(run)
    reader = method_reading(run, config, method)
    data = run_data_path(run, config, data)
    grid = open_viewgrid(data)
    check_applies(reader, data, grid.meta)
    if not grid.has_views:
        raise file_error(data, "stores no view thumbnails (/test/views); prepare it with thumbnails to use lar show")
    meta, test = load_test(data)
    env = ViewGridEnv(test, meta, device=device)
    chosen = pick_instances(env.n_instances, instances, seed)
    generator = torch.Generator(device=env.device).manual_seed(seed)
    inst = torch.as_tensor(chosen, dtype=torch.long, device=env.device)
    agent, starts, T = reader.load_agent(run, device=device), env.random_starts(inst, generator), int(config["T"])
    completed = None
    with torch.no_grad():
        if reader.task == "completion":  # the glimpses, each titled with the error it leaves
            pixels = getattr(agent, "pixels", False)
            if pixels:
                agent.data = data  # the thumbnails are its targets: read where the file is now
            drawn = generator.get_state()
            done = agent.complete(env, inst, starts, T, greedy=True, generator=generator)
            poses, beliefs = done.poses, [[f"error {e:.0f}" for e in row] for row in done.errors.tolist()]
            truths = ["look-around"] * len(chosen)
            if pixels:  # the same episodes again, for the grid they leave
                generator.set_state(drawn)
                completed = agent.completed_grid(env, inst, starts, T, True, generator)
        else:
            rollout = agent.rollout(env, inst, starts, T, greedy=True, generator=generator)
            poses = rollout.poses
            beliefs = [[meta.classes[int(c)] for c in row] for row in rollout.log_probs.argmax(dim=-1).cpu().numpy()]
            truths = [meta.classes[int(test.labs[i])] for i in chosen]
    poses = poses.cpu().numpy()
    thumbs = grid.load_views("test", chosen)
    rows = np.arange(len(chosen))[:, None]
    return Episodes(
        title=f"{reader.name} on {config['dataset']} (seed {config['seed']})",
        instances=chosen,
        ids=[test.ids[i] for i in chosen],
        truths=truths,
        poses=poses,
        beliefs=beliefs,
        views=thumbs[rows, poses[..., 0], poses[..., 1]],
        grid_shape=meta.grid.shape,
        valid=None if test.valid is None else test.valid[chosen],
        completed=None if completed is None else _as_images(completed, thumbs.shape),
        truth_grid=None if completed is None else thumbs,
    )


def _as_images(grid: torch.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    """Completed pixel targets (N, V, h * w * C) in [0, 1] as thumbnails of ``shape``, (N,
    n_elev, n_azim, h, w, C) uint8 (a target is its thumbnail flattened, / 255)."""
    return (grid.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy().reshape(shape)


def _mosaic(views: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """One picture of a grid's views (n_elev, n_azim, h, w, 3), elevation up and azimuth right
    (as the pose grid panel), a white line between views and missing views grey."""
    n_elev, n_azim, h, w, c = views.shape
    canvas = np.full((n_elev * (h + 1) - 1, n_azim * (w + 1) - 1, c), 255, dtype=np.uint8)
    for e in range(n_elev):
        for a in range(n_azim):
            top, left = (n_elev - 1 - e) * (h + 1), a * (w + 1)
            missing = valid is not None and not valid[e, a]
            canvas[top : top + h, left : left + w] = 140 if missing else views[e, a]
    return canvas


def draw(episodes: Episodes, out: str | Path, provenance: dict[str, Any]) -> Path:
    """One row per instance; each step a panel: the view (left) and its place on the pose grid
    (right, as in the paper's figure); the label believed after the step is its title, green when
    right and red when wrong (black where no truth is known: UNLABELLED). The grid keeps its true proportions (square for 12 x 12). A look-around
    run that completes pixels gets two more panels a row: the grid it completed after the last
    step (the views seen pasted in, as the error counts them) and the true grid."""
    n, T = episodes.poses.shape[:2]
    plt = pyplot()
    ratios, width = [3.0, 2.0] * T, 3.3 * T + 0.6
    if episodes.completed is not None:  # each mosaic as wide as its grid's proportions ask
        n_elev, n_azim, h, w = episodes.completed.shape[1:5]
        wide = 2.0 * (n_azim * w) / (n_elev * h)
        ratios, width = ratios + [wide, wide], width + 2 * 1.1 * wide
    fig = plt.figure(figsize=(width, 2.3 * n + 0.6))
    rows = fig.add_gridspec(n, len(ratios), width_ratios=ratios, hspace=0.4, wspace=0.06)
    for r in range(n):
        for t in range(T):
            ax = fig.add_subplot(rows[r, 2 * t])
            ax.imshow(episodes.views[r, t])
            ax.set_xticks([])
            ax.set_yticks([])
            guess, truth = episodes.beliefs[r][t], episodes.truths[r]
            judged = truth != UNLABELLED and not guess.startswith("error ")
            colour = ("tab:green" if guess == truth else "tab:red") if judged else "black"
            ax.set_title(f"t={t + 1}: {guess}", fontsize=9, color=colour)
            if t == 0:
                ax.set_ylabel(f"{episodes.ids[r]}\n({episodes.truths[r]})", fontsize=9)
            valid = None if episodes.valid is None else episodes.valid[r]
            _grid_panel(fig.add_subplot(rows[r, 2 * t + 1]), episodes.grid_shape, episodes.poses[r], t, valid)
        if episodes.completed is not None and episodes.truth_grid is not None:
            valid = None if episodes.valid is None else episodes.valid[r]
            for column, (grid, title) in enumerate(
                ((episodes.completed[r], f"completed after t={T}"), (episodes.truth_grid[r], "truth"))
            ):
                ax = fig.add_subplot(rows[r, 2 * T + column])
                ax.imshow(_mosaic(grid, valid))
                ax.set_xticks([])
                ax.set_yticks([])
                ax.set_title(title, fontsize=9)
    fig.suptitle(
        f"{episodes.title}: chosen views\n(grid: elevation up, azimuth right; red = current pose,"
        " blue = seen before, grey = missing view)",
        fontsize=10,
    )
    meta_png = {
        "Software": f"lar {__version__}",
        "Description": json.dumps({"created": utc_now(), **provenance, "instances": episodes.instances.tolist()}),
    }
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110, metadata=meta_png)
    plt.close(fig)
    return out


def show_run(
    run_dir: str | Path,
    out: str | Path,
    instances: int = 4,
    seed: int = 0,
    device: str = "cpu",
    method: str | None = None,
    data: str | Path | None = None,
) -> Path:
    """The picture of ``chosen_views`` as a PNG that records the run, method and seed it shows."""
    episodes = chosen_views(run_dir, instances, seed, resolve_device(device), method, data)
    return draw(episodes, out, {"run": str(Path(run_dir)), "method": method, "seed": seed})
