"""Choosing the best open-loop table on validation: a fixed move per start proprioception and step.

The search is greedy, step by step: the move before view 2 is chosen for every start value b
at once (each b's episodes are scored apart), then, with it fixed, the move before view 3, and
so on. A *judge* scores each move of each episode by two numbers, the second breaking ties of
the first (then the motion set's order breaks ties), summed over a start value's episodes.
For recognition (:func:`recognition_judge`) they are whether the model classifies the episode
right after the view the move leads to (that step's own classifier) and the log-probability
of the true class; the look-around task has its own judge (its completion error,
``lar_cli.training.completion.completion_judge``). A start value that no
validation episode has keeps random moves. The M candidates of a step share every view before
it, so each step costs one greedy rollout of the validation episodes up to the view before,
then one step of every (episode, move) pair (:meth:`ActiveRecognizer.branch`): about
(T-1)/2 + M (T-1)/T validation passes in all (M moves; 35 and T=5: 30), where rolling every
candidate out from the start would cost about M x T / 2 (~90).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer
from lar_cli.models.walks import OpenLoop

SEARCH_ROWS = 8192  # (episode, move) pairs per forward pass (bounded memory)


def searches_after(epoch: int) -> bool:
    """Whether training chooses the table again after this (1-based) epoch: 1, 2, 4, 8, ...

    A search costs several epochs' time on the built-in benchmark (M = 35, T = 5: about 5x an
    epoch of 2,048 episodes), and the model, hence the best table, changes most in the first
    epochs; doubling the interval keeps the searches to log2 of the epochs (six in 60) and the
    run within about 1.8x random-recurrent's time.
    """
    return epoch >= 1 and epoch & (epoch - 1) == 0


# judge(instances, starts, T, walk): per episode and move (N, M), a score and its tie-break
# (higher is better) of the episodes that follow ``walk`` up to view T-1 and then take the move.
Judge = Callable[[torch.Tensor, torch.Tensor, int, OpenLoop], tuple[torch.Tensor, torch.Tensor]]


def _last_move_log_probs(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int, walk: OpenLoop
) -> torch.Tensor:
    """The class log-posterior after view T of greedy episodes that follow ``walk`` and then
    take each move, (N, M, C) (see :meth:`ActiveRecognizer.branch`)."""
    chunk = max(1, SEARCH_ROWS // env.n_moves)
    parts = [
        model.branch(env, instances[lo : lo + chunk], starts[lo : lo + chunk], T, walk)
        for lo in range(0, len(instances), chunk)
    ]
    return torch.log_softmax(torch.cat(parts), dim=2)


def recognition_judge(model: ActiveRecognizer, env: ViewGridEnv) -> Judge:
    """Recognition's judge: whether the episode is classified right after the move's view, and
    the log-probability of its true class."""

    def judge(
        instances: torch.Tensor, starts: torch.Tensor, T: int, walk: OpenLoop
    ) -> tuple[torch.Tensor, torch.Tensor]:
        log_probs = _last_move_log_probs(model, env, instances, starts, T, walk)
        labels = env.labels[instances]
        truth = log_probs.gather(2, labels[:, None, None].expand(-1, env.n_moves, 1))[..., 0]  # (N, M)
        return (log_probs.argmax(dim=2) == labels[:, None]).float(), truth

    return judge


def _per_start_value(values: torch.Tensor, bins: torch.Tensor, n_bins: int) -> torch.Tensor:
    """Per move and start value, the sum of ``values`` (N, M) over the episodes of that start
    value (``bins``, N): (M, bins)."""
    return values.new_zeros((n_bins, values.shape[1])).index_add_(0, bins, values).t()


def best_of(score: torch.Tensor, tie_break: torch.Tensor) -> torch.Tensor:
    """Per column (a start value), the row (a move) of highest ``score``, of those the highest
    ``tie_break``, of those the first: both (M, bins)."""
    most = score == score.max(dim=0, keepdim=True).values
    return tie_break.masked_fill(~most, float("-inf")).argmax(dim=0)


@torch.no_grad()
def choose_open_loop(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    judge: Judge | None = None,
) -> torch.Tensor:
    """Choose ``model.open_loop`` greedily on these (validation) episodes by ``judge``
    (recognition's unless given); return the table."""
    judge = judge or recognition_judge(model, env)
    table = torch.full_like(model.open_loop, -1)
    bins = env.proprio_index_cells(env.cell(starts))
    n_bins = table.shape[0]
    seen = torch.bincount(bins, minlength=n_bins) > 0
    for t in range(min(T - 1, table.shape[1])):
        score, tie_break = judge(instances, starts, t + 2, OpenLoop(table))
        chosen = best_of(_per_start_value(score, bins, n_bins), _per_start_value(tie_break, bins, n_bins))
        table[:, t] = torch.where(seen, chosen, -1)
    model.open_loop.copy_(table)
    return table
