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
from lar_cli.models.parts import Actor, Aggregator, ClassifierBank, Lookahead, Sensor

POLICIES = ("learned", "random")
READOUTS = ("step", "average", "first")


def sample(log_probs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """One draw per row from categorical log-probabilities, by the Gumbel-max trick.

    Exact sampling like ``torch.multinomial``, but a handful of elementwise ops: several times
    cheaper for the small (batch x moves) matrices of a training step.
    """
    uniform = torch.rand(log_probs.shape, generator=generator, device=log_probs.device)
    gumbel = -torch.log(-torch.log(uniform.clamp_min(1e-20)))
    return (log_probs + gumbel).argmax(dim=1)


def _over_time(per_step: list[torch.Tensor]) -> torch.Tensor | None:
    """Stack per-step (B, ...) tensors into (B, T, ...); None when there were no steps."""
    return torch.stack(per_step, dim=1) if per_step else None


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
    move_log_probs: torch.Tensor | None  # (B, T-1): log pi of the moves taken (learned policy)
    entropy: torch.Tensor | None  # (B, T-1): policy entropy at each choice, for monitoring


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
        """Run a batch of T-step episodes; moves from the actor (arg-max or sampled) or random."""
        policy = policy or self.spec.policy
        if policy == "learned" and self.actor is None:
            raise ValueError("this model has no actor; roll it out with policy='random'")
        batch = len(instances)
        state = self.aggregator.initial(batch, env.device)
        a = state[0]
        pose = starts
        table = self.sensor.motion_table(env.motions)  # row 0: the first view's "no motion"
        motion = None if table is None else table[0].expand(batch, -1)
        masked = env.valid is not None
        aggregates, poses, moves, proprios, log_probs, entropies = [], [], [], [], [], []
        proprio = env.proprio(pose)[:, : self.spec.proprio_dim]
        for t in range(T):
            if t:
                if policy == "learned":
                    mask = env.move_mask(instances, pose) if masked else None
                    logp = self.actor(a, proprios[-1], mask)
                    choice = logp.detach()  # the choice itself is not differentiated
                    move = choice.argmax(dim=1) if greedy else sample(choice, generator)
                    log_probs.append(logp.gather(1, move[:, None]).squeeze(1))
                    entropies.append(torch.special.entr(choice.exp()).sum(dim=1))
                else:
                    move = env.random_moves(instances, pose, generator)
                pose = env.move(pose, move)
                motion = None if table is None else table[move + 1]
                proprio = env.proprio(pose)[:, : self.spec.proprio_dim]
                moves.append(move)
            a, state = self.aggregator(self.sensor(env.observe(instances, pose), motion), state)
            aggregates.append(a)
            poses.append(pose)
            proprios.append(proprio)
        taken = _over_time(moves) if moves else torch.zeros((batch, 0), dtype=torch.long, device=env.device)
        motions = torch.cat([env.motion_vectors(None, batch)[:, None], env.motions[taken].float()], dim=1)
        return Trajectory(
            aggregates=_over_time(aggregates),
            poses=_over_time(poses),
            moves=taken,
            motions=motions,
            proprio=_over_time(proprios),
            move_log_probs=_over_time(log_probs),
            entropy=_over_time(entropies),
        )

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
