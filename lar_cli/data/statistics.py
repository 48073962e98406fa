"""Statistics of a split's views, shared by every method that standardises its input.

CNN activations are non-negative and heavy-tailed and HOG cells are small, so both the neural
sensor and the per-pose classifiers standardise each feature dimension with the mean and
standard deviation of the training views; one function computes them for both.
"""

from __future__ import annotations

import torch

from lar_cli.data.viewgrid import SplitData


def view_statistics(split: SplitData, rows: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-dimension mean and standard deviation over every existing view of ``split``, as
    float32 (F,) tensors; missing views (``valid`` False) hold placeholders and do not count.

    One pass over blocks of ``rows`` views, each converted to float32 on its own, so a float16
    SUN360-scale split is never converted as a whole and a block stays in the CPU's cache.
    The sums are taken about a reference (the first block's mean), which keeps float32 blocks
    exact enough for the variance (no cancellation of two large sums) and lets the running
    totals be float64 vectors instead of float64 copies of every view.
    """
    feats = torch.from_numpy(split.feats)  # shares the split's memory
    views = feats.reshape(-1, feats.shape[-1])
    valid = None if split.valid is None else torch.from_numpy(split.valid).reshape(-1)
    total = torch.zeros(views.shape[1], dtype=torch.float64)
    squares = torch.zeros_like(total)
    reference: torch.Tensor | None = None
    count = 0
    for lo in range(0, len(views), rows):
        block = views[lo : lo + rows]
        if valid is not None:
            block = block[valid[lo : lo + rows]]
        if len(block) == 0:
            continue
        if reference is None:
            reference = block.float().mean(dim=0)
        block = block.float() - reference  # a new tensor: .float() of float32 views is the split itself
        total += block.sum(dim=0).double()
        squares += (block * block).sum(dim=0).double()
        count += len(block)
    if reference is None:
        reference = torch.zeros(views.shape[1])
    shift = total / max(count, 1)
    std = (squares / max(count, 1) - shift * shift).clamp_min(0).sqrt()
    return (reference.double() + shift).float(), std.float()
