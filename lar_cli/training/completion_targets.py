"""What the look-around task completes: each view's target, features or pixels.

*Features*: a view's feature vector standardised with the training views' mean and spread,
projected onto their ``target_dim`` main directions (principal components of the training
views) and scaled so that the training views' targets have a mean square of 1: an error of 1
(1000 in the table's unit) is that of predicting the average view. *Pixels*, the papers': a
view's thumbnail, h x w x C numbers in [0, 1] (uint8 / 255), read from the data file's
``/{split}/views``. The recipe lives in the DECODER's buffers (:class:`lar_cli.models.parts.
Decoder`), so a run computes the very targets it was trained for on any split.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import cast

import h5py
import numpy as np
import torch

from lar_cli.core.errors import LarError, file_error
from lar_cli.data.statistics import view_statistics
from lar_cli.data.viewgrid import SplitData, decode_bytes, open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.models.parts import Decoder
from lar_cli.training.configs import CompletionConfig
from lar_cli.training.context import TrainContext

ROWS = 4096  # views per block when fitting or computing targets (bounded memory)


def fit_targets(decoder: Decoder, split: SplitData) -> None:
    """Set ``decoder``'s target recipe from the training views (see the module's docstring);
    pixels have a fixed recipe (/ 255), with nothing to fit."""
    if decoder.target == "pixels":
        return
    mean, std = view_statistics(split)
    scale = 1.0 / std.clamp_min(1e-6)
    views = _existing_views(split)
    dim = views.shape[1]
    covariance = torch.zeros((dim, dim), dtype=torch.float64)
    for lo in range(0, len(views), ROWS):
        block = (views[lo : lo + ROWS].float() - mean) * scale
        covariance += (block.T @ block).double()
    covariance /= max(len(views), 1)
    values, vectors = torch.linalg.eigh(covariance)  # ascending
    order = values.argsort(descending=True)[: decoder.view_dim]
    basis = vectors[:, order].float()
    basis *= torch.where(basis.sum(dim=0) < 0, -1.0, 1.0)  # a fixed sign per direction
    kept = values[order].clamp_min(0).sum() / decoder.view_dim  # the targets' mean square, unscaled
    decoder.target_mean.copy_(mean)
    decoder.target_scale.copy_(scale)
    decoder.target_basis.copy_(basis)
    decoder.target_norm.fill_(float(kept.clamp_min(1e-12).rsqrt()))


def _existing_views(split: SplitData) -> torch.Tensor:
    views = torch.from_numpy(split.feats).reshape(-1, split.feats.shape[-1])
    return views if split.valid is None else views[torch.from_numpy(split.valid).reshape(-1)]


@torch.no_grad()
def grid_targets(decoder: Decoder, env: ViewGridEnv, thumbnails: np.ndarray | None = None) -> torch.Tensor:
    """Every view's target on ``env``'s split, (N, V, D) float32 on its device; a pixel decoder's
    are made of ``thumbnails``, the split's (N, n_elev, n_azim, h, w, C) uint8 (``/{split}/views``)."""
    if decoder.target == "pixels":
        if thumbnails is None:
            raise LarError("a pixel look-around model's targets are its split's thumbnails, and none were given")
        if tuple(thumbnails.shape[:3]) != (env.n_instances, env.n_elev, env.n_azim):
            raise LarError(f"thumbnails of shape {tuple(thumbnails.shape)} for a split of {env.n_instances} grids")
        views = torch.from_numpy(np.ascontiguousarray(thumbnails)).reshape(-1, *thumbnails.shape[3:])
    else:
        views = env.feats.reshape(-1, env.feature_dim)
    if not len(views):
        return torch.zeros((env.n_instances, env.n_elev * env.n_azim, decoder.view_dim), device=env.device)
    blocks = [decoder.targets(views[lo : lo + ROWS].to(env.device)) for lo in range(0, len(views), ROWS)]
    return torch.cat(blocks).view(env.n_instances, env.n_elev * env.n_azim, -1)


def completion_target(config: CompletionConfig, thumbnails: np.ndarray | None) -> str:
    """What the DECODER completes, "pixels" or "features": ``config.target``, where ``auto`` is
    pixels when the training split's ``thumbnails`` are known (the file stores them)."""
    if config.target == "pixels" and thumbnails is None:
        raise LarError("target=pixels completes the views' thumbnails, and this data has none")
    return "pixels" if config.target != "features" and thumbnails is not None else "features"


def read_thumbnails(path: str | Path, split: str) -> np.ndarray:
    """All the thumbnails of a split of a view-grid file, (N, n_elev, n_azim, h, w, C) uint8."""
    grid = open_viewgrid(path, (split,))
    if not grid.has_views:
        raise file_error(path, f"/{split}/views: this file stores no thumbnails")
    with h5py.File(path, "r") as handle:
        return handle[f"{split}/views"][()]


def with_thumbnails(context: TrainContext) -> TrainContext:
    """``context`` with its training and validation splits' thumbnails, read from the run's data
    file, where its config's target completes them (pixels; auto on a file that stores them);
    unchanged otherwise. target=pixels on a file without thumbnails: one line naming the file."""
    config = cast(CompletionConfig, context.config)
    if config.target == "features" or (context.train.views is not None and context.val.views is not None):
        return context
    data = context.run.read_config().get("data") if context.run.config_path.is_file() else None
    if data is not None and open_viewgrid(data, ("train", "val")).has_views:
        train, val = (replace(getattr(context, s), views=read_thumbnails(data, s)) for s in ("train", "val"))
        return replace(context, train=train, val=val)
    if config.target == "pixels":
        where = data if data is not None else context.run.path
        raise file_error(
            where,
            "stores no view thumbnails, which target=pixels completes (prepare it with --thumbnails, or use"
            " target=features)",
        )
    return context


def env_thumbnails(path: str | Path, env: ViewGridEnv) -> np.ndarray:
    """The thumbnails of the split of the view-grid file ``path`` that ``env`` was made from:
    the one whose instances' ids (and, where several splits agree on them, features) are the
    environment's (what a pixel look-around agent is scored on, when it is handed an environment
    alone)."""
    path = Path(path)
    if not path.is_file():
        raise file_error(
            path,
            "not found: a pixel look-around run reads its targets, the views' thumbnails, from the data file"
            " it was trained on",
        )
    with h5py.File(path, "r") as handle:
        same = [
            split
            for split in ("test", "val", "train")
            if split in handle
            and len(handle[f"{split}/ids"]) == env.n_instances
            and [decode_bytes(x) for x in handle[f"{split}/ids"][()]] == env.ids
        ]
        if len(same) > 1:
            feats = env.feats.cpu().numpy()
            same = [split for split in same if np.array_equal(handle[f"{split}/feats"][()], feats)]
    if not same:
        raise file_error(
            path, "holds no split with the instances being scored; a pixel look-around run reads their thumbnails there"
        )
    return read_thumbnails(path, same[0])
