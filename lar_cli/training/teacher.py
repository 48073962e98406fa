"""A one-step teacher for the learned policy: the move whose next view best names the true class.

REINFORCE on the 0/1 reward of the last step tells the actor only whether a whole episode ended
right. On the built-in benchmark that signal settled the policy on one move within a few epochs,
whatever it saw (docs/training.md, "The policy's learning signal"). A training scene, though, is
a whole view grid: from any point of an explored episode the views every move would bring are
there to look at. The teacher does that: before each view t+1 of every training episode it
branches the episode over all M moves (:meth:`ActiveRecognizer.branch`) and takes the allowed
move after which the model's own classifier of step t+1 gives the true class the highest
log-odds. The actor is then also trained by cross-entropy toward those moves
(:func:`lar_cli.training.objective.hybrid_loss`, ``teacher``). It cannot see the label, so it
learns which move tends to reveal the most from what it has seen so far: what a policy that
reads its views needs.

Cost: one further step of B x M episodes at each of the T-1 choices, where exploring and
replaying an episode sense 2T views: with 35 moves and T = 5 an epoch takes about 14x as long
(``benchmarks/teacher_cost.py``).
"""

from __future__ import annotations

import torch

from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, Trajectory
from lar_cli.models.walks import Replay


def true_class_log_odds(scores: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """log p(y) - log(1 - p(y)) of the true class y from class scores (B, M, C): (B, M).

    The log-odds order moves as log p(y) does, but from the raw scores it does not saturate:
    once a recogniser knows a training scene, log p(y) rounds to 0 after many moves in float32,
    and those exact ties would all go to the first move of the motion set.
    """
    index = labels[:, None, None].expand(-1, scores.shape[1], 1)
    truth = scores.gather(2, index)[..., 0]
    others = scores.scatter(2, index, float("-inf")).logsumexp(dim=2)
    return truth - others


@torch.no_grad()
def teacher_moves(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, trajectory: Trajectory, labels: torch.Tensor
) -> torch.Tensor:
    """The teacher's move at each choice of these explored episodes, (B, T-1).

    Choice t (before view t+1) branches the episode's first t views over every move; of the
    moves allowed where the episode is, the one of highest :func:`true_class_log_odds` under
    the classifier of step t+1 (of equals, the first in the motion set). The model is read in
    evaluation mode (see :meth:`ActiveRecognizer.branch`), so teaching leaves its batch-norm
    statistics and the training episodes' random draws as they were.
    """
    starts, walk = trajectory.poses[:, 0], Replay(trajectory.moves)
    choices = []
    for t in range(1, trajectory.moves.shape[1] + 1):
        odds = true_class_log_odds(model.branch(env, instances, starts, t + 1, walk), labels)
        if env.valid is not None:
            here = env.cell(trajectory.poses[:, t - 1])
            odds = odds.masked_fill(~env.move_mask_cells(instances, here), float("-inf"))
        choices.append(odds.argmax(dim=1))
    return torch.stack(choices, dim=1)
