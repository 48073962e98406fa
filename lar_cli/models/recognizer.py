"""The composed network and its batched rollout: SENSOR -> AGGREGATOR -> ACTOR, per time step.

One class serves every neural method of the table; they differ only by a few fields of
:class:`ModelSpec` (which cell, learned policy or a content-blind walk, with or without LOOKAHEAD) and by
how the per-step outputs are read out (see :func:`answer`).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn
from torch.distributions import Categorical

from lar_cli.env import ViewGridEnv
from lar_cli.models.parts import Actor, Aggregator, ClassifierBank, Critic, Decoder, Lookahead, Sensor
from lar_cli.models.walks import OpenLoop, Walk, large_moves, nearest_allowed, random_walk

# "learned" is the ACTOR; "transferred" the policy of a frozen look-around model (the GUIDE);
# the others are content-blind walks (lar_cli.models.walks)
POLICIES = ("learned", "transferred", "random", "large-moves", "open-loop")
WALKS: dict[str, Walk] = {"random": random_walk, "large-moves": large_moves}
READOUTS = ("step", "average", "first")


def gumbel_noise(shape: tuple[int, ...], generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """Standard Gumbel noise: arg-max(log p + noise) is an exact draw from p (the Gumbel-max trick).

    Drawn for a whole episode at once, it makes each step's sampling a single add and arg-max.
    Exploring samples this way rather than with ``Categorical.sample``, which draws from torch's
    global generator only (a rollout's moves follow its ``generator``) and took 473 against
    23 us a step at batch 32 (benchmarks/README_train.md); the log-probabilities and the
    entropy that training differentiates come from ``Categorical`` (:meth:`ActiveRecognizer._policy`).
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
    index = torch.cat([moves.new_zeros(len(moves), 1), moves + 1], dim=1)  # row 0: no motion yet (T=1: no moves)
    return table.index_select(0, index.reshape(-1)).view(*index.shape, -1)


@contextmanager
def evaluation_mode(model: nn.Module) -> Iterator[None]:
    """``model`` in evaluation mode while inside (batch-norm's running statistics, no dropout),
    then back in the mode it was in."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def _at(per_step: torch.Tensor | None, t: int) -> torch.Tensor | None:
    """Step t of a (B, T, ...) tensor, or None."""
    return None if per_step is None else per_step[:, t]


@dataclass(frozen=True)
class ModelSpec:
    """The architecture; stored in every checkpoint so a run can be rebuilt without its data."""

    feature_dim: int
    n_moves: int
    n_classes: int  # 0: no CLASSIFIER bank (a look-around model names nothing)
    proprio_dim: int  # 0 when proprioception is off or the grid has no proprioceptive axis
    n_steps: int  # how many per-step classifiers (the training horizon T)
    hidden: int = 256
    motion_dim: int = 16  # 0: the sensor ignores motion (a pose-agnostic single-view net)
    cell: str = "rnn"
    dropout: float = 0.0
    view_dropout: float = 0.0
    policy: str = "learned"  # one of POLICIES
    open_loop_bins: int = 0  # the "open-loop" table's rows: one per start proprioception value
    actor_head: str = "softmax"
    actor_norm: bool = False  # LayerNorm on the actor's input (see parts.Actor)
    lookahead: bool = False
    n_views: int = 0  # > 0: a DECODER completes the grid's n_views views (look-around)
    view_dim: int = 0  # the size of each view's completion target
    target: str = "features"  # what the DECODER completes of each view: "features" or "pixels"
    guide: dict[str, Any] | None = None  # policy "transferred": the look-around model's spec
    critic: bool = False  # a CRITIC of the actor's choices (look-around's critic baseline)
    decoder_width: int = 512  # the DECODER's hidden layer

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class GuideWalk:
    """A frozen model's greedy moves as a walk (the transferred look-around policy)."""

    guide: ActiveRecognizer

    @torch.no_grad()
    def __call__(
        self, env: ViewGridEnv, instances: torch.Tensor, cells: torch.Tensor, T: int, generator: torch.Generator
    ) -> torch.Tensor:
        return self.guide.rollout(env, instances, env.pose(cells), T, True, generator).moves


@dataclass
class Trajectory:
    """What a rollout produced, kept differentiable for the training losses."""

    aggregates: torch.Tensor  # (B, T, H): a_t after each view
    poses: torch.Tensor  # (B, T, 2): the pose of each view
    moves: torch.Tensor  # (B, T-1): index of the move taken before views 2..T
    move_vectors: torch.Tensor  # (B, T, 2): the (d_elev, d_azim) that led to each view (zeros for the first)
    proprio: torch.Tensor  # (B, T, P): proprioception at each view's pose
    move_log_probs: torch.Tensor | None  # (B, T-1): log pi of the moves taken (learned policy, with grad)
    entropy: torch.Tensor | None  # (B, T-1): policy entropy at each choice (idem; the entropy bonus)
    choice_log_probs: torch.Tensor | None = None  # (B, T-1, M): log pi of every move at each choice (idem; the teacher)


@dataclass
class _Episode:
    """An explored episode and what replaying it with gradients needs (no tensor here has a graph)."""

    trajectory: Trajectory
    learned: bool  # moves from the ACTOR (else from a walk)
    cells: torch.Tensor  # (B, T): the grid cell of each view
    allowed: torch.Tensor | None  # (B, T-1, M): the allowed moves at each choice, where views are masked
    prepared: torch.Tensor | None  # (B, T, F): the sensor's input at each step, where exploring sensed it
    dropout: tuple[torch.Tensor | None, torch.Tensor | None]  # the episode's masks (see Sensor.dropout_masks)
    states: tuple[torch.Tensor, ...] | None  # the AGGREGATOR's state (B, T', H) after each view exploring sensed


class ActiveRecognizer(nn.Module):
    """SENSOR, AGGREGATOR, and a CLASSIFIER bank, ACTOR, LOOKAHEAD, DECODER where the spec asks
    for them (a look-around model has a DECODER in place of the classifiers)."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.sensor = Sensor(spec.feature_dim, spec.hidden, spec.motion_dim, spec.dropout, spec.view_dropout)
        self.aggregator = Aggregator(spec.hidden, spec.cell)
        self.classifier = ClassifierBank(spec.hidden, spec.n_classes, spec.n_steps) if spec.n_classes else None
        self.decoder = (
            Decoder(
                spec.hidden,
                spec.proprio_dim,
                spec.n_views,
                spec.view_dim,
                spec.feature_dim,
                spec.decoder_width,
                spec.target,
            )
            if spec.n_views
            else None
        )
        self.actor = (
            Actor(spec.hidden, spec.proprio_dim, spec.n_moves, spec.actor_head, spec.actor_norm)
            if spec.policy == "learned"
            else None
        )
        self.lookahead = Lookahead(spec.hidden, spec.proprio_dim) if spec.lookahead else None
        self.critic = Critic(spec.hidden, spec.proprio_dim) if spec.critic else None
        if spec.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, not {spec.policy!r}")
        self.guide = self._frozen_guide(spec.guide) if spec.policy == "transferred" else None
        if spec.policy == "open-loop":  # chosen by training, saved with the weights; -1: not yet
            steps = max(spec.n_steps - 1, 1)
            self.register_buffer("open_loop", torch.full((spec.open_loop_bins, steps), -1, dtype=torch.long))

    @staticmethod
    def _frozen_guide(spec: dict[str, Any] | None) -> ActiveRecognizer:
        """The look-around model whose policy a transferred model follows: its weights come with
        the checkpoint and are never trained (no gradient; :meth:`train` keeps it in evaluation mode)."""
        if spec is None:
            raise ValueError("a transferred policy needs the look-around model's spec (guide)")
        guide = ActiveRecognizer(ModelSpec(**spec))
        guide.requires_grad_(False)
        return guide.eval()

    def train(self, mode: bool = True) -> ActiveRecognizer:
        """As nn.Module's, but a GUIDE stays in evaluation mode: its batch-norm statistics are
        part of the frozen policy."""
        super().train(mode)
        if self.guide is not None:
            self.guide.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What SGD updates: every parameter but the frozen GUIDE's."""
        return [p for p in self.parameters() if p.requires_grad]

    def walk(self, policy: str | Walk) -> Walk:
        """The walk a policy names (or ``policy`` itself, a walk): a content-blind rule, or the
        GUIDE's greedy policy (it reads views, but of its own model, so it can be walked first)."""
        if not isinstance(policy, str):
            return policy
        if policy == "transferred":
            if self.guide is None:
                raise ValueError("this model has no guide to follow")
            return GuideWalk(self.guide)
        if policy == "open-loop":
            if self.spec.policy != "open-loop":
                raise ValueError("this model has no open-loop table")
            return OpenLoop(self.open_loop)
        if policy not in WALKS:
            raise ValueError(f"no walk named {policy!r} (choose from {', '.join(WALKS)}, open-loop)")
        return WALKS[policy]

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool,
        generator: torch.Generator,
        policy: str | Walk | None = None,
    ) -> Trajectory:
        """Run a batch of T-step episodes; moves from the actor (arg-max or sampled) or a walk
        (a policy name of :data:`POLICIES`, or a :class:`~lar_cli.models.walks.Walk` itself).

        Moves are never differentiated (REINFORCE treats them as samples), so the episode is
        explored step by step without autograd (:meth:`_explore`), recording the views seen,
        the moves and the dropout masks. When gradients are wanted, the explored episode is
        then replayed with autograd (:meth:`_replay`): the sensor over all B x T views at
        once, the recurrence over the T steps, the policy over all B x (T-1) choices. A
        training step is bound by the number of small ops; the replay records a few dozen
        autograd nodes per batch instead of a few dozen per step. Evaluation only explores.
        """
        policy = policy or self.spec.policy
        if policy == "learned" and self.actor is None:
            raise ValueError("this model has no actor; roll it out with policy='random'")
        replay = torch.is_grad_enabled()
        with torch.no_grad():
            episode = self._explore(env, instances, starts, T, greedy, generator, policy, replay)
        if replay:
            self._replay(env, instances, episode)
        return episode.trajectory

    def _explore(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool,
        generator: torch.Generator,
        policy: str | Walk,
        replay: bool,
    ) -> _Episode:
        """The episode step by step: each view, its s_t and a_t, then the next move.

        Sensing updates the sensor's running statistics once per step, as a step-by-step
        rollout does. ``replay``: keep the sensor's input for :meth:`_replay`, which then also
        senses the last view (a_T chooses no move). A walk needs no view, so it is walked
        first, and with a replay to come only the replay senses the views.
        """
        batch = len(instances)
        learned, masked = policy == "learned", env.valid is not None
        sense = learned or not replay
        dropout = self.sensor.dropout_masks(batch, T, env.device)
        noise = gumbel_noise((T - 1, batch, env.n_moves), generator, env.device) if learned and not greedy else None
        table = self.sensor.motion_table(env.motions)
        state = self.aggregator.initial(batch, env.device)
        a = state[0]
        cells, first_rows = env.cell(starts), env.first_rows(instances)
        motion = None if table is None else table[0].expand(batch, -1)  # row 0: the first view's "no motion"
        prepared = torch.empty((batch, T, env.feature_dim), device=env.device) if replay and sense else None
        aggregates, path, moves, proprios, allowed, states = [], [], [], [], [], []
        proprio = env.proprio_cells(cells)[:, : self.spec.proprio_dim]
        walked = None if learned else self.walk(policy)(env, instances, cells, T, generator)
        for t in range(T):
            if t:
                if learned:
                    mask = env.move_mask_cells(instances, cells) if masked else None
                    choice = self.actor.unnormalised(a, proprios[-1], mask)
                    move = choice.argmax(dim=1) if greedy else sample(choice, noise[t - 1])
                    allowed.append(mask)
                else:
                    move = walked[:, t - 1]
                cells = env.move_cells(cells, move)
                motion = None if table is None else table.index_select(0, move + 1)
                proprio = env.proprio_cells(cells)[:, : self.spec.proprio_dim]
                moves.append(move)
            path.append(cells)
            proprios.append(proprio)
            if sense:
                views = self.sensor.prepare(env.stored_views(first_rows + cells), _at(dropout[0], t), _at(prepared, t))
                if not replay or t < T - 1:  # a_T chooses no move: a replay computes it anyway
                    a, state = self.aggregator(self.sensor(views, motion, _at(dropout[1], t)), state)
                    aggregates.append(a)
                    states.append(state)
        taken = _over_time(moves) if moves else torch.zeros((batch, 0), dtype=torch.long, device=env.device)
        cells = _over_time(path)
        trajectory = Trajectory(
            aggregates=_over_time(aggregates),
            poses=env.pose(cells),
            moves=taken,
            move_vectors=env.move_vectors(taken),
            proprio=_over_time(proprios),
            move_log_probs=None,
            entropy=None,
        )
        allowed = _over_time(allowed) if learned and masked else None
        history = tuple(_over_time(list(parts)) for parts in zip(*states)) if states else None
        return _Episode(trajectory, learned, cells, allowed, prepared, dropout, history)

    @torch.no_grad()
    def branch_states(
        self, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int, walk: Walk
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The aggregate a_T (N, M, H) and the cell of view T (N, M) of the N episodes that follow
        ``walk`` up to view T-1 and then take each of the M moves (where a move is not allowed,
        the nearest allowed one, as :class:`OpenLoop` does), and the cells of their views 1..T-1
        that all M share (N, T-1).

        What M rollouts of T steps give, one per last move, for the cost of one rollout of T-1
        steps and one further step of N x M episodes: the episodes share everything before
        their last move. It reads the model as it is (evaluation mode: batch-norm's running
        statistics, so each episode's outcome does not depend on the others in the batch),
        whatever mode it is in.
        """
        generator = torch.Generator(env.device).manual_seed(0)  # a walk's undecided moves draw
        with evaluation_mode(self):
            episode = self._explore(env, instances, starts, T - 1, True, generator, walk, replay=False)
            every_move = torch.arange(env.n_moves, device=env.device).expand(len(instances), 1, -1)
            here, state = episode.cells[:, -1:], tuple(s[:, -1:] for s in episode.states)
            a, cells = self._branch_step(env, instances, here, state, every_move)
        return a[:, 0], cells[:, 0], episode.cells

    @torch.no_grad()
    def branch_choices(
        self, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, walk: Walk, candidates: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`branch_states` at every choice of one walk at once: the aggregates (N, C, K, H)
        and cells (N, C, K) of the episodes that follow ``walk`` to view c and then take move
        ``candidates[:, c-1, k]`` (N, C, K), for each choice c = 1..C.

        The walk is explored once (its states after views 1..C are the branches' common pasts)
        and the N x C x K branched steps are taken together, where a choice at a time would
        explore the walk again to each choice (the teacher: lar_cli.training.teacher).
        """
        generator = torch.Generator(env.device).manual_seed(0)
        with evaluation_mode(self):
            episode = self._explore(env, instances, starts, candidates.shape[1], True, generator, walk, replay=False)
            return self._branch_step(env, instances, episode.cells, episode.states, candidates)

    def _branch_step(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        here: torch.Tensor,
        states: tuple[torch.Tensor, ...],
        moves: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One further view from each of C points of N episodes, in each of K ``moves`` (N, C, K):
        the aggregates (N, C, K, H) and the cells reached (N, C, K), from the cells ``here``
        (N, C) and the aggregator's states there (each (N, C, H)). A move not allowed is
        replaced by the nearest allowed one; the K branches of a point share its recurrence
        term (:meth:`Aggregator.branch`)."""
        n, points, k = moves.shape
        pair_instances = instances[:, None, None].expand(n, points, k).reshape(-1)
        from_cells = here[:, :, None].expand(n, points, k).reshape(-1)
        move = nearest_allowed(env, pair_instances, from_cells, moves.reshape(-1))
        cells = env.move_cells(from_cells, move)
        table = self.sensor.motion_table(env.motions)
        motion = None if table is None else table.index_select(0, move + 1)
        views = self.sensor.prepare(env.stored_views(env.first_rows(pair_instances) + cells), None)
        s = self.sensor(views, motion, None).view(n * points, k, -1)
        a = self.aggregator.branch(s, tuple(part.reshape(n * points, -1) for part in states))
        return a.view(n, points, k, -1), cells.view(n, points, k)

    @torch.no_grad()
    def branch(
        self, env: ViewGridEnv, instances: torch.Tensor, starts: torch.Tensor, T: int, walk: Walk
    ) -> torch.Tensor:
        """Class scores after view T, (N, M, C), of the branched episodes of :meth:`branch_states`."""
        return self.classify_at(self.branch_states(env, instances, starts, T, walk)[0], T)

    @torch.no_grad()
    def classify_at(self, aggregates: torch.Tensor, T: int) -> torch.Tensor:
        """Class scores (..., C) of aggregates a_T (..., H) by the classifier of step T, read in
        evaluation mode (running statistics: each row's scores do not depend on the others)."""
        flat = aggregates.reshape(-1, 1, aggregates.shape[-1])
        with evaluation_mode(self):
            return self.classifier(flat, first_step=T - 1).view(*aggregates.shape[:-1], -1)

    def _replay(self, env: ViewGridEnv, instances: torch.Tensor, episode: _Episode) -> None:
        """Recompute the explored episode's a_t (and log pi of its moves) with autograd, in place.

        The sensor's batch-norm normalises each step with its own batch statistics, so this is
        the step-by-step graph's forward pass over the same views, moves and dropout masks
        (tests/test_models.py compares every parameter's gradient with it).
        """
        trajectory, (view_mask, merge_mask) = episode.trajectory, episode.dropout
        table = self.sensor.motion_table(env.motions)
        prepared, batch, steps = episode.prepared, *episode.cells.shape
        counted = steps - 1  # the steps whose views exploring sensed (see _explore)
        if prepared is None:  # a walk: every view at once
            rows = env.first_rows(instances)[:, None] + episode.cells
            seen = env.stored_views(rows.reshape(-1)).view(batch, steps, -1)
            prepared, counted = self.sensor.prepare(seen, view_mask), 0
        s = self.sensor(prepared, _motion_rows(table, trajectory.moves), merge_mask, counted)
        trajectory.aggregates = self.aggregator.sequence(s)
        if episode.learned and trajectory.moves.shape[1]:  # only the training losses use them
            policy = self._policy(trajectory, episode.allowed)
            trajectory.move_log_probs, trajectory.entropy = policy.log_prob(trajectory.moves), policy.entropy()
            trajectory.choice_log_probs = policy.logits

    def _policy(self, trajectory: Trajectory, allowed: torch.Tensor | None) -> Categorical:
        """The policy at every choice, a batch of (B, T-1) distributions over the moves.

        The actor treats every choice independently (LayerNorm, Linear), so it is evaluated
        once over all B x (T-1) choices: the very distributions the moves were drawn from.
        """
        return self.actor(trajectory.aggregates[:, :-1], trajectory.proprio[:, :-1], allowed)

    def classify(self, trajectory: Trajectory) -> torch.Tensor:
        """Class scores after every step, (B, T, C), each from its own classifier."""
        return self.classifier(trajectory.aggregates)

    def complete(self, trajectory: Trajectory, views: torch.Tensor | None = None) -> torch.Tensor:
        """DECODER's completion of the whole grid after every step, (B, T, V, D), or of the
        frame's ``views`` alone, (B, T, K, D)."""
        if self.decoder is None:
            raise ValueError("this model has no decoder (it is not a look-around model)")
        return self.decoder(trajectory.aggregates, trajectory.proprio, views)

    def forecast(self, trajectory: Trajectory, aggregates: torch.Tensor | None = None) -> torch.Tensor:
        """LOOKAHEAD's forecasts of a_2..a_T from a_1..a_{T-1} and the moves taken, (B, T-1, H).

        ``aggregates`` lets the caller pass a_1..a_T through a gradient-scaling op first.
        """
        if self.lookahead is None:
            raise ValueError("this model has no lookahead module")
        a = trajectory.aggregates if aggregates is None else aggregates
        return self.lookahead(a[:, :-1], trajectory.move_vectors[:, 1:], trajectory.proprio[:, :-1])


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
    policy: str | Walk | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Evaluate episodes: the class log-posterior after every step (B, T, C), poses, moves.

    ``readout`` says how the per-step outputs become the answer after step t: ``step`` (that
    step's classifier), ``average`` (class likelihoods averaged over steps 1..t), ``first``
    (the first view's answer; the agent never moves: the single-view row). ``policy`` can
    replace the trained policy, e.g. random moves for a single-view net ("random average").
    """
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {READOUTS}, not {readout!r}")
    steps = 1 if readout == "first" else T
    with evaluation_mode(model):
        traj = model.rollout(env, instances, starts, steps, greedy, generator, policy)
        log_probs = torch.log_softmax(model.classify(traj), dim=2)
    poses = traj.poses
    if readout == "first":
        log_probs = log_probs.expand(-1, T, -1).clone()
        poses = poses.expand(-1, T, -1).clone()
    elif readout == "average":
        counts = torch.arange(1, T + 1, device=log_probs.device, dtype=log_probs.dtype).log()
        log_probs = torch.logcumsumexp(log_probs, dim=1) - counts[None, :, None]
    return log_probs, poses, traj.moves
