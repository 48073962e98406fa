"""A one-step teacher for the learned policy (a *demo sidekick*): the move whose next view helps most.

REINFORCE on one reward per episode tells the actor only whether a whole episode went well. On
the built-in benchmark that signal settled the recognition policy on one move within a few
epochs, whatever it saw (docs/training.md, "Why REINFORCE's policies do not beat the sweep").
A training scene, though, is a whole view grid: from any point of an explored episode the views
every move would bring are there to look at. The teacher does that: before each view t+1 of every training
episode it branches the episode over the M moves, or K of them (``teacher_candidates``), all
choices at once (:meth:`ActiveRecognizer.branch_choices`), and takes the allowed move that scores best under the task's own judge of the branched aggregate:

- recognition: the classifier of step t+1 gives the true class the highest log-odds
  (:func:`recognition_score`);
- look-around: the decoder's completion of the whole grid is closest to the truth
  (``lar_cli.training.completion``), the demo sidekick of Ramakrishnan & Grauman (ECCV 2018),
  there computed with full observation of the training scene as here.

The actor is then also trained by cross-entropy toward those moves (``teacher`` in the losses).
It cannot see the label or the unseen views, so it learns which move tends to reveal the most
from what it has seen so far: what a policy that reads its views needs. One implementation
serves both tasks; only the score differs.

Cost: one further step of B x K episodes at each of the T-1 choices, where exploring and
replaying an episode sense 2T views. Scoring every move (K = M = 35 at T = 5) is the costly
part of a taught epoch; ``teacher_candidates`` scores K of them, the policy's likeliest and
random others (:func:`candidate_moves`; ``benchmarks/teacher_cost.py`` measures both).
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


def candidate_moves(
    trajectory: Trajectory, n_moves: int, candidates: int, generator: torch.Generator | None
) -> torch.Tensor:
    """The moves the teacher scores at each choice of the trajectory, (B, T-1, K) in motion-set order.

    ``candidates`` = 0 (or >= M): all M moves. Otherwise K = ``candidates`` of them: the policy's
    ceil(K/2) likeliest at that choice (the trajectory's ``choice_log_probs``) and the rest drawn
    uniformly from the other moves, so the teacher both checks what the policy would do and
    can find a better move that the policy does not yet favour.
    """
    batch, choices = trajectory.moves.shape
    device = trajectory.moves.device
    if not 0 < candidates < n_moves:
        return torch.arange(n_moves, device=device).expand(batch, choices, -1)
    if trajectory.choice_log_probs is None:
        raise ValueError("scoring a subset of the moves needs the policy's log-probabilities (a training rollout)")
    priority = torch.rand((batch, choices, n_moves), generator=generator, device=device)
    likeliest = trajectory.choice_log_probs.topk((candidates + 1) // 2, dim=2).indices
    priority.scatter_(2, likeliest, 2.0)  # above every uniform draw: always kept
    return priority.topk(candidates, dim=2).indices.sort(dim=2).values


@torch.no_grad()
def teacher_moves(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    instances: torch.Tensor,
    trajectory: Trajectory,
    score: BranchScore,
    candidates: int = 0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The teacher's move at each choice of these explored episodes, (B, T-1).

    Choice t (before view t+1) branches the episode's first t views over the moves of
    :func:`candidate_moves` (every move at ``candidates`` = 0; otherwise its random ones come
    from ``generator``); of those allowed where the episode is, the one of highest ``score``
    (of equals, the first in the motion set). All choices are branched at once
    (:meth:`ActiveRecognizer.branch_choices`). The model is read in evaluation mode, so
    teaching leaves its batch-norm statistics as they were, and with every move scored it
    draws nothing: the training episodes' random draws are those of an untaught run.
    """
    starts, choices = trajectory.poses[:, 0], trajectory.moves.shape[1]
    candidates = candidate_moves(trajectory, env.n_moves, candidates, generator)
    aggregates, cells = model.branch_choices(env, instances, starts, Replay(trajectory.moves), candidates)
    taught = []
    for t in range(1, choices + 1):
        value = score(t + 1, aggregates[:, t - 1], cells[:, t - 1])  # (B, K)
        if env.valid is not None:
            allowed = env.move_mask_cells(instances, env.cell(trajectory.poses[:, t - 1]))
            value = value.masked_fill(~allowed.gather(1, candidates[:, t - 1]), float("-inf"))
        taught.append(candidates[:, t - 1].gather(1, value.argmax(dim=1, keepdim=True))[:, 0])
    return torch.stack(taught, dim=1)
