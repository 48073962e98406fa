"""Pictures of what a trained policy looked at: for a few test instances, the view chosen at each
step, where it lies on the pose grid, and the label believed after it (the paper's figure of
selected views). Thumbnails come from the data file's ``/{split}/views``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lar_cli import __version__
from lar_cli.data.viewgrid import open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.errors import LarError, file_error
from lar_cli.evaluation.evaluate import load_test, run_config, run_data_path
from lar_cli.evaluation.plots import plt
from lar_cli.methods import get_method
from lar_cli.provenance import atomic_path, utc_now
from lar_cli.runs import RunDir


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
    ax.imshow(canvas, origin="lower", interpolation="nearest", aspect="auto")
    ax.set_xticks(np.arange(-0.5, n_azim, 1), minor=True)
    ax.set_yticks(np.arange(-0.5, n_elev, 1), minor=True)
    ax.grid(which="minor", color="white", linewidth=0.6)
    ax.tick_params(which="both", length=0, labelbottom=False, labelleft=False)


def show_run(run_dir: str | Path, out: str | Path, instances: int = 4, seed: int = 0,
             device: str = "cpu") -> Path:
    """Draw the greedy episodes of a few seeded test instances from seeded random starts."""
    run = RunDir(run_dir)
    config = run_config(run)
    data = run_data_path(run, config)
    grid = open_viewgrid(data)
    if not grid.has_views:
        raise file_error(data, "stores no view thumbnails (/test/views); prepare it with thumbnails to use lar show")
    meta, test = load_test(data)
    env = ViewGridEnv(test, meta, device=device)
    chosen = pick_instances(env.n_instances, instances, seed)
    T = int(config["T"])
    generator = torch.Generator(device=env.device).manual_seed(seed)
    inst = torch.as_tensor(chosen, dtype=torch.long, device=env.device)
    with torch.no_grad():
        rollout = get_method(config["method"]).load_agent(run, device=device).rollout(
            env, inst, env.random_starts(inst, generator), T, greedy=True, generator=generator
        )
    poses = rollout.poses.cpu().numpy()
    beliefs = rollout.log_probs.argmax(dim=-1).cpu().numpy()
    thumbs = grid.load_views("test", chosen)
    fig = plt.figure(figsize=(2.0 * T + 0.4, 2.75 * len(chosen)))
    rows = fig.add_gridspec(2 * len(chosen), T, height_ratios=[3, 1] * len(chosen), hspace=0.35, wspace=0.08)
    for r, index in enumerate(chosen):
        truth = meta.classes[int(test.labs[index])]
        for t in range(T):
            e, a = poses[r, t]
            ax = fig.add_subplot(rows[2 * r, t])
            ax.imshow(thumbs[r, e, a])
            ax.set_xticks([])
            ax.set_yticks([])
            guess = meta.classes[int(beliefs[r, t])]
            ax.set_title(f"t={t + 1}: {guess}", fontsize=9, color="tab:green" if guess == truth else "tab:red")
            if t == 0:
                ax.set_ylabel(f"{test.ids[index]}\n({truth})", fontsize=9)
            valid = None if test.valid is None else test.valid[index]
            _grid_panel(fig.add_subplot(rows[2 * r + 1, t]), meta.grid.shape, poses[r], t, valid)
    fig.suptitle(f"{config['method']} on {config['dataset']} (seed {config['seed']}): chosen views,"
                 " red = current pose on the grid", fontsize=10)
    meta_png = {"Software": f"lar {__version__}",
                "Description": json.dumps({"created": utc_now(), "run": str(run.path), "seed": seed,
                                           "instances": chosen.tolist()})}
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110, metadata=meta_png)
    plt.close(fig)
    return out
