"""Statistics of a split's views, shared by every method that standardises its input.

CNN activations are non-negative and heavy-tailed and HOG cells are small, so both the neural
sensor and the per-pose classifiers standardise each feature dimension with the mean and
standard deviation of the training views; one function computes them for both.
"""

from __future__ import annotations

import torch

from lar_cli.data.viewgrid import SplitData


def view_statistics(split: SplitData, rows: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and standard deviation over every existing view of ``split``, as
    float32 (F,) tensors; missing views (``valid`` False) hold placeholders and do not count.

    Accumulated in float64 over blocks of ``rows`` views, so the transient copies stay a few
    tens of MB and a float16 SUN360-scale split is never converted as a whole.
    """
    feats = torch.from_numpy(split.feats)  # shares the split's memory
    views = feats.reshape(-1, feats.shape[-1])
    valid = None if split.valid is None else torch.from_numpy(split.valid).reshape(-1)
    total = torch.zeros(views.shape[1], dtype=torch.float64)
    squares = torch.zeros_like(total)
    count = 0
    for lo in range(0, len(views), rows):
        block = views[lo : lo + rows]
        if valid is not None:
            block = block[valid[lo : lo + rows]]
        block = block.double()
        total += block.sum(dim=0)
        squares += (block * block).sum(dim=0)
        count += len(block)
    mean = total / max(count, 1)
    std = (squares / max(count, 1) - mean * mean).clamp_min(0).sqrt()
    return mean.float(), std.float()
