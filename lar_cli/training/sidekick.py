"""The reward sidekick of Ramakrishnan & Grauman, "Sidekick Policy Learning for Active Visual
Exploration" (ECCV 2018): a look-around policy is rewarded, early in training, for looking at the
views that are most informative about their scene.

Informativeness is computed with full observation, where training has it: a trained one-view
model (a finished ``look-around-one-view`` run on the same data file) completes every training
scene from each of its views alone, and a view's informativeness is how much lower that error is
than the scene's average over its views. The bonus for a view not seen before in the episode is
that informativeness, in the error's own unit, times a weight that falls linearly to 0 over the
first epochs (the sidekick teaches early, then the task's own reward takes over): see
:func:`lar_cli.training.completion.view_bonus`. ``LookAround.train`` wires the two together.
"""

from __future__ import annotations

import numpy as np
import torch

from lar_cli.core.errors import LarError
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer
from lar_cli.training.completion import completion_error_per_step
from lar_cli.training.completion_targets import grid_targets
from lar_cli.training.loop import load_model
from lar_cli.training.transfer import source_run

SIDEKICKS = ("look-around-one-view",)  # the methods whose runs can score the views


def load_sidekick(sidekick_from: str, data_sha256: str, device: str) -> ActiveRecognizer:
    """The best model of the finished one-view run ``sidekick_from``, checked to be trained on
    the same data file."""
    run = source_run(sidekick_from, SIDEKICKS, "sidekick_from", data_sha256)
    return load_model(run, "best", device)


@torch.no_grad()
def view_informativeness(
    sidekick: ActiveRecognizer, env: ViewGridEnv, thumbnails: np.ndarray | None = None
) -> torch.Tensor:
    """(N, C): for each scene of ``env`` and each cell, the scene's mean one-view completion
    error less the error after that view alone (0 for a view that does not exist);
    ``thumbnails``: the split's, where the sidekick completes pixels."""
    if sidekick.spec.target == "pixels" and thumbnails is None:
        raise LarError("the sidekick completes pixels and this run features: train the sidekick with target=features")
    n_cells = env.n_elev * env.n_azim
    instances = torch.arange(env.n_instances, device=env.device).repeat_interleave(n_cells)
    starts = env.pose(torch.arange(n_cells, device=env.device).repeat(env.n_instances))
    generator = torch.Generator(env.device).manual_seed(0)  # one step: nothing is drawn
    errors, _ = completion_error_per_step(
        sidekick, env, grid_targets(sidekick.decoder, env, thumbnails), instances, starts, 1, True, generator
    )
    alone = errors[:, 0].view(env.n_instances, n_cells) / 1000
    valid = torch.ones_like(alone, dtype=torch.bool) if env.valid is None else env.valid.view(env.n_instances, -1)
    mean = (alone * valid).sum(dim=1, keepdim=True) / valid.sum(dim=1, keepdim=True).clamp_min(1)
    return torch.where(valid, mean - alone, torch.zeros_like(alone))
