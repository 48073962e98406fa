"""The rollout read as the paper writes it: one step after another, differentiated by autograd.

``ActiveRecognizer.rollout`` explores an episode without autograd and then replays it batched,
which is fast but hard to read. This is the same computation written plainly, the reference the
fast path is tested against (tests/test_models.py: the same aggregates, gradients and batch-norm
statistics). For t = 1..T, with the moves m_t given (REINFORCE treats them as samples):

    pi_t = ACTOR(a_{t-1}, p_{t-1})              the policy over moves (learned policies only)
    x_t  = view at the cell that m_t leads to    (the first view: the start cell)
    s_t  = SENSOR(x_t, m_t)                     what was seen, and how the camera moved
    a_t  = AGGREGATOR(s_t, a_{t-1})             the memory of the episode so far

The CLASSIFIER, LOOKAHEAD and DECODER read the a_t afterwards (``ActiveRecognizer.answer``,
``forecast``, ``complete``).
"""

from __future__ import annotations

import torch

from lar_cli.env import ViewGridEnv
from lar_cli.models.recognizer import ActiveRecognizer, Trajectory

Masks = tuple[torch.Tensor | None, torch.Tensor | None]  # the episode's dropout masks (view, merge)


def reference_rollout(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    instances: torch.Tensor,
    starts: torch.Tensor,
    moves: torch.Tensor,
    dropout: Masks = (None, None),
) -> Trajectory:
    """The episodes from ``starts`` (B, 2) that took ``moves`` (B, T-1), step by step."""
    view_mask, merge_mask = dropout
    motion_rows = model.sensor.motion_table(env.motions)  # row 0: no move yet; row m + 1: move m
    state = model.aggregator.initial(len(instances), env.device)
    cells, aggregates, log_probs, entropy = [env.cell(starts)], [], [], []
    for t in range(moves.shape[1] + 1):
        motion = motion_rows[0].expand(len(instances), -1)
        if t:
            move = moves[:, t - 1]
            if model.actor is not None:
                policy = model.actor(aggregates[-1], proprioception(model, env, cells[-1]), None)
                log_probs.append(policy.log_prob(move))
                entropy.append(policy.entropy().detach())
            cells.append(env.move_cells(cells[-1], move))
            motion = motion_rows[move + 1]
        view = model.sensor.prepare(env.observe_cells(instances, cells[-1]), _at(view_mask, t))
        s = model.sensor(view, motion, _at(merge_mask, t))
        a, state = model.aggregator(s, state)
        aggregates.append(a)
    return Trajectory(
        aggregates=torch.stack(aggregates, dim=1),
        poses=env.pose(torch.stack(cells, dim=1)),
        moves=moves,
        move_vectors=torch.cat([torch.zeros(len(instances), 1, 2, device=env.device), env.motions[moves].float()], 1),
        proprio=torch.stack([proprioception(model, env, cell) for cell in cells], dim=1),
        move_log_probs=torch.stack(log_probs, dim=1) if log_probs else None,
        entropy=torch.stack(entropy, dim=1) if entropy else None,
    )


def proprioception(model: ActiveRecognizer, env: ViewGridEnv, cells: torch.Tensor) -> torch.Tensor:
    """p_t: the known pose coordinate at ``cells``, as wide as the model reads it."""
    return env.proprio_cells(cells)[:, : model.spec.proprio_dim]


def _at(mask: torch.Tensor | None, t: int) -> torch.Tensor | None:
    return None if mask is None else mask[:, t]
