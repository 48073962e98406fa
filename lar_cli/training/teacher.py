"""A one-step teacher for the learned policy (a *demo sidekick*): the move whose next view helps most.

REINFORCE on one reward per episode tells the actor only whether a whole episode went well. On
the built-in benchmark that signal settled the recognition policy on one move within a few
epochs, whatever it saw (docs/training.md, "The policy's learning signal"). A training scene,
though, is a whole view grid: from any point of an explored episode the views every move would
bring are there to look at. The teacher does that: before each view t+1 of every training
episode it branches the episode over all M moves (:meth:`ActiveRecognizer.branch_states`) and
takes the allowed move that scores best under the task's own judge of the branched aggregate:

- recognition: the classifier of step t+1 gives the true class the highest log-odds
  (:func:`recognition_score`);
- look-around: the decoder's completion of the whole grid is closest to the truth
  (``lar_cli.training.completion``), the demo sidekick of Ramakrishnan & Grauman (ECCV 2018),
  there computed with full observation of the training scene as here.

The actor is then also trained by cross-entropy toward those moves (``teacher`` in the losses).
It cannot see the label or the unseen views, so it learns which move tends to reveal the most
from what it has seen so far: what a policy that reads its views needs. One implementation
serves both tasks; only the score differs.

Cost: one further step of B x M episodes at each of the T-1 choices, where exploring and
replaying an episode sense 2T views: with 35 moves and T = 5 an epoch takes about 14x as long
(``benchmarks/teacher_cost.py``).
"""

from __future__ import annotations

from collections.abc import Callable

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


# a judge of branched episodes: (view number t+1, aggregates (N, M, H), cells (N, M)) -> (N, M),
# higher is better
BranchScore = Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor]


def recognition_score(model: ActiveRecognizer, labels: torch.Tensor) -> BranchScore:
    """Recognition's judge: the true class's log-odds under the classifier of the branched step."""
    return lambda view, aggregates, _cells: true_class_log_odds(model.classify_at(aggregates, view), labels)


@torch.no_grad()
def teacher_moves(
    model: ActiveRecognizer, env: ViewGridEnv, instances: torch.Tensor, trajectory: Trajectory, score: BranchScore
) -> torch.Tensor:
    """The teacher's move at each choice of these explored episodes, (B, T-1).

    Choice t (before view t+1) branches the episode's first t views over every move; of the
    moves allowed where the episode is, the one of highest ``score`` (of equals, the first in
    the motion set). The model is read in evaluation mode (see
    :meth:`ActiveRecognizer.branch_states`), so teaching leaves its batch-norm statistics and
    the training episodes' random draws as they were.
    """
    starts, walk = trajectory.poses[:, 0], Replay(trajectory.moves)
    choices = []
    for t in range(1, trajectory.moves.shape[1] + 1):
        aggregates, cells, _ = model.branch_states(env, instances, starts, t + 1, walk)
        value = score(t + 1, aggregates, cells)
        if env.valid is not None:
            here = env.cell(trajectory.poses[:, t - 1])
            value = value.masked_fill(~env.move_mask_cells(instances, here), float("-inf"))
        choices.append(value.argmax(dim=1))
    return torch.stack(choices, dim=1)
