"""The composed network and its batched rollout: SENSOR -> AGGREGATOR -> ACTOR, per time step.

One class serves every neural method of the table; they differ only by a few fields of
:class:`ModelSpec` (which cell, learned or random policy, with or without LOOKAHEAD) and by
how the per-step outputs are read out (see :func:`answer`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from lar_cli.env import ViewGridEnv
from lar_cli.models.parts import Actor, Aggregator, ClassifierBank, Lookahead, Sensor, SensorTape

POLICIES = ("learned", "random")
READOUTS = ("step", "average", "first")


def gumbel_noise(shape: tuple[int, ...], generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """Standard Gumbel noise: arg-max(log p + noise) is an exact draw from p (the Gumbel-max trick).

    Drawn for a whole episode at once, it makes each step's sampling a single add and arg-max:
    several times cheaper than ``torch.multinomial`` for small (batch x moves) matrices.
    """
    uniform = torch.rand(shape, generator=generator, device=device)
    return -torch.log(-torch.log(uniform.clamp_min(1e-20)))


def sample(log_probs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """One draw per row from categorical log-probabilities (up to a constant per row), given :func:`gumbel_noise`."""
    return (log_probs + noise).argmax(dim=1)


def _over_time(per_step: list[torch.Tensor]) -> torch.Tensor | None:
    """Stack per-step (B, ...) tensors into (B, T, ...); None when there were no steps."""
    return torch.stack(per_step, dim=1) if per_step else None


def _motion_rows(table: torch.Tensor | None, moves: torch.Tensor) -> torch.Tensor | None:
    """The motion pipeline's rows (B, T, H) for the views of episodes that took ``moves`` (B, T-1)."""
    if table is None:
        return None
    index = torch.cat([torch.zeros_like(moves[:, :1]), moves + 1], dim=1)  # row 0: no motion yet
    return table.index_select(0, index.reshape(-1)).view(*index.shape, -1)


def _at(per_step: torch.Tensor | None, t: int) -> torch.Tensor | None:
    """Step t of a (B, T, ...) tensor, or None."""
    return None if per_step is None else per_step[:, t]


@dataclass(frozen=True)
class ModelSpec:
    """The architecture; stored in every checkpoint so a run can be rebuilt without its data."""

    feature_dim: int
    n_moves: int
    n_classes: int
    proprio_dim: int  # 0 when proprioception is off or the grid has no proprioceptive axis
    n_steps: int  # how many per-step classifiers (the training horizon T)
    hidden: int = 256
    motion_dim: int = 16  # 0: the sensor ignores motion (a pose-agnostic single-view net)
    cell: str = "rnn"
    dropout: float = 0.0
    view_dropout: float = 0.0
    policy: str = "learned"
    actor_head: str = "softmax"
    actor_norm: bool = False  # LayerNorm on the actor's input (see parts.Actor)
    lookahead: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Trajectory:
    """What a rollout produced, kept differentiable for the training losses."""

    aggregates: torch.Tensor  # (B, T, H): a_t after each view
    poses: torch.Tensor  # (B, T, 2): the pose of each view
    moves: torch.Tensor  # (B, T-1): index of the move taken before views 2..T
    motions: torch.Tensor  # (B, T, 2): the motion that led to each view (zeros for the first)
    proprio: torch.Tensor  # (B, T, P): proprioception at each view's pose
    move_log_probs: torch.Tensor | None  # (B, T-1): log pi of the moves taken (learned policy, with grad)
    entropy: torch.Tensor | None  # (B, T-1): policy entropy at each choice, for monitoring (idem)


@dataclass
class _Episode:
    """An explored episode and what making it differentiable needs: the sensor's s_t and tape."""

    trajectory: Trajectory
    masks: list[torch.Tensor] | None  # (B, M) allowed moves at each choice, where views are masked
    s: torch.Tensor | None  # (B, T, H): the sensor's output at each step
    tape: SensorTape | None  # what the sensor's backward pass needs (see parts.SensorTape)


class ActiveRecognizer(nn.Module):
    """SENSOR, AGGREGATOR, CLASSIFIER bank, and ACTOR / LOOKAHEAD where the spec asks for them."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.sensor = Sensor(spec.feature_dim, spec.hidden, spec.motion_dim, spec.dropout, spec.view_dropout)
        self.aggregator = Aggregator(spec.hidden, spec.cell)
        self.classifier = ClassifierBank(spec.hidden, spec.n_classes, spec.n_steps)
        self.actor = (
            Actor(spec.hidden, spec.proprio_dim, spec.n_moves, spec.actor_head, spec.actor_norm)
            if spec.policy == "learned"
            else None
        )
        self.lookahead = Lookahead(spec.hidden, spec.proprio_dim) if spec.lookahead else None

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool,
        generator: torch.Generator,
        policy: str | None = None,
    ) -> Trajectory:
        """Run a batch of T-step episodes; moves from the actor (arg-max or sampled) or random.

        Moves are never differentiated (REINFORCE treats them as samples), so the episode is
        explored step by step without recording gradients, keeping what the backward pass
        needs; when gradients are wanted the explored values are then attached to the
        weights by a few hand-differentiated autograd nodes (:meth:`_attach`). A training
        step is bound by the number of small ops: this records a handful of autograd nodes
        per batch instead of a dozen per step, and never computes the forward pass twice.
        Random moves do not depend on what was seen, so when training them, exploring walks
        the grid first and then senses all T views at once. (Evaluation keeps the
        step-by-step pass: its batches are large, and one pass over all B x T views at once
        was slower than T passes over cache-sized ones.)
        """
        policy = policy or self.spec.policy
        if policy == "learned" and self.actor is None:
            raise ValueError("this model has no actor; roll it out with policy='random'")
        attach = torch.is_grad_enabled()
        table = self.sensor.motion_table(env.motions)  # with gradients where they are wanted
        with torch.no_grad():
            episode = self._explore(env, instances, starts, T, greedy, generator, policy, attach, table)
        if attach:
            episode.trajectory.aggregates = self._attach(table, episode)
        trajectory = episode.trajectory
        if attach and policy == "learned" and T > 1:  # only the training losses use them
            trajectory.move_log_probs, trajectory.entropy = self._policy(trajectory, episode.masks)
        return trajectory

    def _explore(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool,
        generator: torch.Generator,
        policy: str,
        keep_tape: bool,
        table: torch.Tensor | None,
    ) -> _Episode:
        """The episode step by step: each view, its s_t and a_t, then the next move.

        ``keep_tape`` keeps the sensor's s_t and tape for :meth:`_attach`. Random moves need
        no view, so with gradients to come the walk comes first and the views are sensed after.
        ``table``: the sensor's :meth:`~Sensor.motion_table` for the env's moves.
        """
        batch = len(instances)
        state = self.aggregator.initial(batch, env.device)
        a = state[0]
        cells, first_rows = env.cell(starts), env.first_rows(instances)
        motion = None if table is None else table[0].expand(batch, -1)  # row 0: the first view's "no motion"
        view_masks, merge_masks = self.sensor.dropout_masks(batch, T, env.device)
        learned, masked = policy == "learned", env.valid is not None
        blind = keep_tape and not learned
        noise = gumbel_noise((T - 1, batch, env.n_moves), generator, env.device) if learned and not greedy else None
        aggregates, path, moves, proprios, masks, sensed, tapes = [], [], [], [], [], [], []
        prepared = torch.empty((batch, T, env.feature_dim), device=env.device) if keep_tape and not blind else None
        proprio = env.proprio_cells(cells)[:, : self.spec.proprio_dim]
        for t in range(T):
            if t:
                if learned:
                    mask = env.move_mask_cells(instances, cells) if masked else None
                    choice = self.actor.unnormalised(a, proprios[-1], mask)
                    move = choice.argmax(dim=1) if greedy else sample(choice, noise[t - 1])
                    masks.append(mask)
                else:
                    move = env.random_moves_cells(instances, cells, generator)
                cells = env.move_cells(cells, move)
                motion = None if table is None else table.index_select(0, move + 1)
                proprio = env.proprio_cells(cells)[:, : self.spec.proprio_dim]
                moves.append(move)
            path.append(cells)
            proprios.append(proprio)
            if blind:
                continue
            step_masks = (_at(view_masks, t), _at(merge_masks, t))
            views = env.stored_views(first_rows + cells)
            s, tape = self.sensor.step(views, motion, step_masks, _at(prepared, t))
            a, state = self.aggregator(s, state)
            aggregates.append(a)
            if keep_tape:
                sensed.append(s)
                tapes.append(tape)
        taken = _over_time(moves) if moves else torch.zeros((batch, 0), dtype=torch.long, device=env.device)
        motions = torch.cat([env.motion_vectors(None, batch)[:, None], env.motions[taken].float()], dim=1)
        cells = _over_time(path)
        s, tape = None, None
        if blind:  # every view of the walk at once
            seen = env.stored_views((first_rows[:, None] + cells).reshape(-1)).view(batch, T, -1)
            s, tape = self.sensor.forward_views(
                self.sensor.prepare(seen, view_masks), _motion_rows(table, taken), merge_masks
            )  # fmt: skip
        elif keep_tape:
            s, tape = _over_time(sensed), SensorTape.over_time(prepared, tapes, merge_masks)
        trajectory = Trajectory(
            aggregates=_over_time(aggregates),
            poses=env.pose(cells),
            moves=taken,
            motions=motions,
            proprio=_over_time(proprios),
            move_log_probs=None,
            entropy=None,
        )
        return _Episode(trajectory, masks if masked and learned else None, s, tape)

    def _attach(self, table: torch.Tensor | None, episode: _Episode) -> torch.Tensor:
        """a_1..a_T (B, T, H) of an explored episode, attached to the sensor's and aggregator's weights."""
        rows = _motion_rows(table, episode.trajectory.moves)
        s = self.sensor.differentiable(episode.s, rows, episode.tape)
        return self.aggregator.replay(s, episode.trajectory.aggregates)

    def _policy(
        self, trajectory: Trajectory, masks: list[torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """log pi of the moves taken and the policy's entropy at every choice, (B, T-1) each.

        The rollout chooses each move without recording gradients; the policy is evaluated
        again here, over all B x (T-1) choices in one batch, to differentiate it. The actor
        treats rows independently (LayerNorm, Linear), so this is the very distribution the
        moves were sampled from, at a fraction of the per-step autograd overhead.
        """
        a = trajectory.aggregates[:, :-1]
        batch, choices, hidden = a.shape
        mask = None if masks is None else torch.stack(masks, dim=1).reshape(batch * choices, -1)
        log_probs = self.actor(
            a.reshape(batch * choices, hidden), trajectory.proprio[:, :-1].reshape(batch * choices, -1), mask
        )
        taken = log_probs.gather(1, trajectory.moves.reshape(-1, 1)).reshape(batch, choices)
        entropy = torch.special.entr(log_probs.detach().exp()).sum(dim=1).reshape(batch, choices)
        return taken, entropy

    def classify(self, trajectory: Trajectory) -> torch.Tensor:
        """Class scores after every step, (B, T, C), each from its own classifier."""
        return self.classifier(trajectory.aggregates)

    def forecast(self, trajectory: Trajectory, aggregates: torch.Tensor | None = None) -> torch.Tensor:
        """LOOKAHEAD's forecasts of a_2..a_T from a_1..a_{T-1} and the moves taken, (B, T-1, H).

        ``aggregates`` lets the caller pass a_1..a_T through a gradient-scaling op first.
        """
        if self.lookahead is None:
            raise ValueError("this model has no lookahead module")
        a = trajectory.aggregates if aggregates is None else aggregates
        return self.lookahead(a[:, :-1], trajectory.motions[:, 1:], trajectory.proprio[:, :-1])


@torch.no_grad()
def answer(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    greedy: bool,
    generator: torch.Generator,
    readout: str = "step",
    policy: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Evaluate episodes: the class log-posterior after every step (B, T, C), poses, moves.

    ``readout`` says how the per-step outputs become the answer after step t: ``step`` (that
    step's classifier), ``average`` (class likelihoods averaged over steps 1..t), ``first``
    (the first view's answer; the agent never moves: the single-view row). ``policy`` can
    replace the trained policy, e.g. random moves for a single-view net ("random average").
    """
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {READOUTS}, not {readout!r}")
    was_training = model.training
    model.eval()
    steps = 1 if readout == "first" else T
    traj = model.rollout(env, instances, starts, steps, greedy, generator, policy)
    log_probs = torch.log_softmax(model.classify(traj), dim=2)
    poses = traj.poses
    if readout == "first":
        log_probs = log_probs.expand(-1, T, -1).clone()
        poses = poses.expand(-1, T, -1).clone()
    elif readout == "average":
        counts = torch.arange(1, T + 1, device=log_probs.device, dtype=log_probs.dtype).log()
        log_probs = torch.logcumsumexp(log_probs, dim=1) - counts[None, :, None]
    model.train(was_training)
    return log_probs, poses, traj.moves
