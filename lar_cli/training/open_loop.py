"""Choosing the best open-loop table on validation: a fixed move per start proprioception and step.

The search is greedy, step by step: the move before view 2 is chosen for every start value b
at once (each b's episodes are scored apart), then, with it fixed, the move before view 3, and
so on. A move's score is the number of validation episodes the model classifies right after
the view it leads to (that step's own classifier); equal counts are broken by the summed
log-probability of the true class, then by the motion set's order. A start value that no
validation episode has keeps random moves. Cost: M x (T-1) greedy rollouts of 2..T steps over
the validation episodes, about M x T / 2 validation passes (M moves; 35 and T=5: ~90).
"""

from __future__ import annotations

import torch

from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, answer
from lar_cli.models.walks import OpenLoop

SEARCH_BATCH = 2048  # episodes per forward pass (bounded memory)


def searches_after(epoch: int) -> bool:
    """Whether training chooses the table again after this (1-based) epoch: 1, 2, 4, 8, ...

    A search costs several epochs' time on the built-in benchmark (M = 35, T = 5: about 4x an
    epoch), and the model, hence the best table, changes most in the first epochs; doubling
    the interval keeps the searches to log2 of the epochs (six in 60) and the run within about
    1.5x random-recurrent's time.
    """
    return epoch >= 1 and epoch & (epoch - 1) == 0


def _last_step_log_probs(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int, walk: OpenLoop
) -> torch.Tensor:
    """The class log-posterior after view T of greedy episodes that follow ``walk``, (N, C)."""
    generator = torch.Generator(env.device).manual_seed(0)  # only a move not chosen yet draws
    parts = []
    for lo in range(0, len(instances), SEARCH_BATCH):
        idx, pose = instances[lo : lo + SEARCH_BATCH], starts[lo : lo + SEARCH_BATCH]
        parts.append(answer(model, env, idx, pose, T, True, generator, "step", walk)[0][:, -1])
    return torch.cat(parts)


def best_of(correct: torch.Tensor, loglik: torch.Tensor) -> torch.Tensor:
    """Per column (a start value), the row (a move) of most ``correct``, of those the highest
    ``loglik``, of those the first: both (M, bins)."""
    most = correct == correct.max(dim=0, keepdim=True).values
    return loglik.masked_fill(~most, float("-inf")).argmax(dim=0)


@torch.no_grad()
def choose_open_loop(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int
) -> torch.Tensor:
    """Choose ``model.open_loop`` greedily on these (validation) episodes; return the table."""
    table = torch.full_like(model.open_loop, -1)
    bins = env.proprio_index_cells(env.cell(starts))
    n_bins, labels = table.shape[0], env.labels[instances]
    seen = torch.bincount(bins, minlength=n_bins) > 0
    for t in range(min(T - 1, table.shape[1])):
        correct = torch.zeros((env.n_moves, n_bins), device=env.device)
        loglik = torch.zeros_like(correct)
        for move in range(env.n_moves):
            candidate = table.clone()
            candidate[:, t] = move
            log_probs = _last_step_log_probs(model, env, instances, starts, t + 2, OpenLoop(candidate))
            hits = (log_probs.argmax(dim=1) == labels).float()
            correct[move] = torch.bincount(bins, weights=hits, minlength=n_bins)
            loglik[move] = torch.bincount(bins, weights=log_probs.gather(1, labels[:, None])[:, 0], minlength=n_bins)
        table[:, t] = torch.where(seen, best_of(correct, loglik), -1)
    model.open_loop.copy_(table)
    return table
