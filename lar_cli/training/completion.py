"""The look-around task: complete the whole view grid from a few glimpses, label-free.

Jayaraman & Grauman, "Learning to Look Around" (CVPR 2018) and Ramakrishnan, Jayaraman &
Grauman (Science Robotics 2019) train the policy to choose the glimpses from which the unseen
views are best predicted: a dense signal that needs no label and does not fade when a recogniser
knows its training scenes by heart. The model is lar's SENSOR, AGGREGATOR and ACTOR with a
DECODER (:class:`lar_cli.models.parts.Decoder`) that predicts every view after every step.

- **Targets.** ``target`` (CompletionConfig) says what they are, the views' features or their
  thumbnails' pixels (``auto``: pixels where the data file stores thumbnails); how each is made
  is :mod:`lar_cli.training.completion_targets`.
- **The frame.** Where the agent cannot know its azimuth (a panorama: the azimuth wraps and is
  not proprioceptive), the grid is completed in the episode's own frame, its azimuths counted
  from the first view's; the elevation is known and absolute.
- **Loss.** The mean squared error of the completion after every step, summed over the steps;
  the actor by REINFORCE on the reduction of that error from each choice to the end of the
  episode, err_t - err_T (the papers reward -err_T; err_t is known before choice t, so it is a
  baseline that leaves the gradient unbiased), less the mean of the other episodes of the batch
  (the papers' average-reward baseline, leave-one-out so it stays unbiased) or a learned CRITIC's
  value of the choice (the papers' other baseline); an entropy bonus on
  request; and the one-step teacher (a demo sidekick, :mod:`lar_cli.training.teacher`) on request.
- **Metric.** As the papers: views seen so far are pasted into the completion (they are known),
  the error is averaged over all views of the grid, after each step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np
import torch

from lar_cli.data.statistics import view_statistics
from lar_cli.env import ViewGridEnv
from lar_cli.models import ActiveRecognizer, ModelSpec, Trajectory
from lar_cli.models.recognizer import evaluation_mode
from lar_cli.models.walks import OpenLoop
from lar_cli.training.completion_targets import completion_target, fit_targets, grid_targets, with_thumbnails
from lar_cli.training.configs import ActorConfig, CompletionConfig, LookAroundConfig
from lar_cli.training.context import TrainContext
from lar_cli.training.loop import (
    Recipe,
    Score,
    build_spec,
    make_optimizer,
    resume,
    run_epochs,
    sgd_step,
    start,
    training_batches,
    validation_episodes,
)
from lar_cli.training.objective import imitation_loss
from lar_cli.training.open_loop import Judge, choose_open_loop, searches_after
from lar_cli.training.teacher import BranchScore, teacher_moves

ERROR = Score("val_error", "val error x1000", higher_is_better=False)
EVAL_BATCH = 1024  # episodes per pass when measuring the error (each decodes the whole grid T times)
BRANCH_NUMBERS = 1 << 25  # numbers of branched completions per pass of the open-loop search (bounded memory)


def relative_azimuth(env: ViewGridEnv) -> bool:
    """Whether episodes complete the grid in their own frame: the azimuth wraps and is unknown."""
    return env.wrap_azim and env.proprio_axis != "azimuth"


def episode_frame(env: ViewGridEnv, starts: torch.Tensor) -> torch.Tensor:
    """(B, V): the cell of each view of the episodes' frame, row-major (see the module docstring)."""
    cells = torch.arange(env.n_elev * env.n_azim, device=env.device)
    elev, azim = cells // env.n_azim, cells % env.n_azim
    if not relative_azimuth(env):
        return cells.expand(len(starts), -1)
    return elev * env.n_azim + (azim[None, :] + starts[:, 1:2]) % env.n_azim


@dataclass
class Truth:
    """What the completions of a batch of episodes are compared with."""

    targets: torch.Tensor  # (B, V, D): every view of the frame
    valid: torch.Tensor | None  # (B, V): which exist (None: all)
    frame: torch.Tensor  # (B, V): the cell of each view of the frame

    def of_views(self, views: torch.Tensor) -> Truth:
        """The truth of the frame's ``views`` (K indices) alone."""
        valid = None if self.valid is None else self.valid[:, views]
        return Truth(self.targets[:, views], valid, self.frame[:, views])


def episode_truth(env: ViewGridEnv, targets: torch.Tensor, instances: torch.Tensor, starts: torch.Tensor) -> Truth:
    frame = episode_frame(env, starts)
    valid = None if env.valid is None else env.valid.view(env.n_instances, -1)[instances[:, None], frame]
    return Truth(targets[instances[:, None], frame], valid, frame)


def completion_errors(completion: torch.Tensor, truth: Truth) -> torch.Tensor:
    """Mean squared error per element over the existing views, (B, T), of completions (B, T, V, D)."""
    squared = (completion - truth.targets[:, None]).pow(2).mean(dim=3)  # (B, T, V)
    if truth.valid is None:
        return squared.mean(dim=2)
    weight = truth.valid[:, None].float()
    return (squared * weight).sum(dim=2) / weight.sum(dim=2).clamp_min(1)


def seen_views(cells: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """(B, T, V): whether each view of the frame was seen by step t, from the cells visited (B, T)."""
    hit = frame[:, None, :] == cells[:, :, None]
    return hit.int().cummax(dim=1).values.bool()


def pasted(completion: torch.Tensor, truth: Truth, seen: torch.Tensor) -> torch.Tensor:
    """The completions with the views seen so far replaced by what was seen (the papers' metric)."""
    return torch.where(seen[..., None], truth.targets[:, None], completion)


@torch.no_grad()
def pasted_completions(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    targets: torch.Tensor,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    greedy: bool,
    generator: torch.Generator,
    policy: Any = None,
) -> tuple[torch.Tensor, Truth, torch.Tensor]:
    """A batch of evaluation episodes: the completion after each step with the views seen so far
    pasted in (the papers' metric), (B, T, V, D), what it is compared with, and the poses visited,
    (B, T, 2). What both the error and the drawn grid are made of, so they are of the same
    episodes from a generator in the same state."""
    with evaluation_mode(model):
        traj = model.rollout(env, instances, starts, T, greedy, generator, policy)
        truth = episode_truth(env, targets, instances, starts)
        completion = pasted(model.complete(traj), truth, seen_views(env.cell(traj.poses), truth.frame))
    return completion, truth, traj.poses


def completed_grid(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    targets: torch.Tensor,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    greedy: bool,
    generator: torch.Generator,
    policy: Any = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The completion of each episode after its last step, seen views pasted in, in the grid's own
    cells (the episode's frame undone), (B, V, D), and the poses visited, (B, T, 2) (what ``lar
    show`` draws)."""
    completion, truth, poses = pasted_completions(model, env, targets, instances, starts, T, greedy, generator, policy)
    last = completion[:, -1]
    grid = torch.empty_like(last).scatter_(1, truth.frame[..., None].expand_as(last), last)
    return grid, poses


# ---------------------------------------------------------------------------------------- loss


@dataclass
class CompletionLosses:
    """One batch's losses (the total is what is back-propagated) and its errors."""

    total: torch.Tensor
    reconstruction: float
    reinforce: float
    teacher: float
    reward: float  # mean REINFORCE return of the batch (error reduction, per element)
    critic: float  # the CRITIC's squared error (0 without one)
    errors: torch.Tensor  # (B, T) detached


def leave_one_out_mean(values: torch.Tensor) -> torch.Tensor:
    """Per column, the mean of the *other* rows (B, K): a baseline independent of each row's own draw."""
    return (values.sum(dim=0, keepdim=True) - values) / max(len(values) - 1, 1)


def completion_loss(
    model: ActiveRecognizer,
    traj: Trajectory,
    truth: Truth,
    reward_scale: float = 1.0,
    entropy: float = 0.0,
    teacher: float = 0.0,
    teacher_moves: torch.Tensor | None = None,
    bonus: torch.Tensor | None = None,
    views: torch.Tensor | None = None,
) -> CompletionLosses:
    """Reconstruction + REINFORCE (+ entropy bonus, + the teacher's cross-entropy) for one batch;
    the REINFORCE baseline is the CRITIC's value where the model has one, else the batch's mean.
    ``bonus`` (B, T-1): a reward sidekick's extra reward for views 2..T (:func:`view_bonus`).
    ``views`` (K indices of the frame): the errors are those of these views alone (a sample of
    the grid, :func:`decoded_views`)."""
    if views is not None:
        truth = truth.of_views(views)
    errors = completion_errors(model.complete(traj, views), truth)  # (B, T)
    reconstruction = errors.sum(dim=1).mean()
    total, reinforce, imitation, reward, critic = reconstruction, 0.0, 0.0, 0.0, 0.0
    if traj.move_log_probs is not None and traj.move_log_probs.shape[1]:
        gains = (errors[:, :-1] - errors[:, -1:]).detach()  # error removed from each choice to the end
        if bonus is not None:  # and the bonus of every view from each choice to the end
            gains = gains + bonus.flip(1).cumsum(dim=1).flip(1)
        if model.critic is None:
            baseline = leave_one_out_mean(gains)
        else:
            values = model.critic(traj.aggregates[:, :-1].detach(), traj.proprio[:, :-1])
            regression = (values - gains).pow(2).mean()
            total, critic, baseline = total + regression, float(regression.detach()), values.detach()
        advantage = (gains - baseline) * reward_scale
        rl = -(traj.move_log_probs * advantage).sum(dim=1).mean()
        total = total + rl
        if entropy:
            total = total - entropy * traj.entropy.sum(dim=1).mean()
        if teacher:
            ce = imitation_loss(traj, teacher_moves)
            total = total + teacher * ce
            imitation = float(ce.detach())
        reinforce, reward = float(rl.detach()), float(gains[:, 0].mean())
    return CompletionLosses(
        total, float(reconstruction.detach()), reinforce, imitation, reward, critic, errors.detach()
    )


def completion_score(model: ActiveRecognizer, env: ViewGridEnv, truth: Truth) -> BranchScore:
    """The look-around judge of branched episodes (the demo sidekick): minus the error of the
    decoder's completion after the branched view (the DECODER has no batch-norm or dropout, so
    it reads the same in either mode)."""

    def score(_view: int, aggregates: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        proprio = env.proprio_cells(cells)[..., : model.spec.proprio_dim]
        return -completion_errors(model.decoder(aggregates, proprio), truth)  # (N, M)

    return score


def view_bonus(
    informativeness: torch.Tensor, env: ViewGridEnv, instances: torch.Tensor, poses: torch.Tensor
) -> torch.Tensor:
    """(B, T-1): the reward sidekick's bonus for views 2..T of each episode, the informativeness
    (N, C) of each view (:func:`lar_cli.training.sidekick.view_informativeness`) where the view
    is new to the episode (a view seen again teaches nothing)."""
    cells = env.cell(poses)  # (B, T)
    same = cells[:, :, None] == cells[:, None, :]  # (B, T, T): view t is view s
    earlier = torch.ones(same.shape[1:], dtype=torch.bool, device=cells.device).tril(-1)  # s < t
    new = ~(same & earlier).any(dim=2)
    return (informativeness[instances[:, None], cells] * new)[:, 1:]


def sidekick_weight(config: LookAroundConfig, epoch: int) -> float:
    """The bonus's weight in epoch ``epoch`` (from 0): ``sidekick``, falling linearly to 0 at
    epoch ``sidekick_epochs`` (the sidekick teaches early; the task's own reward then rules)."""
    return config.sidekick * max(0.0, 1.0 - epoch / config.sidekick_epochs)


def completion_judge(model: ActiveRecognizer, env: ViewGridEnv, targets: torch.Tensor) -> Judge:
    """The look-around judge of the best open-loop search (:func:`~lar_cli.training.open_loop.
    choose_open_loop`): minus the error of the completion after the move's view, the views seen
    so far pasted in (the metric), for score and tie-break alike."""

    def judge(
        instances: torch.Tensor, starts: torch.Tensor, T: int, walk: OpenLoop
    ) -> tuple[torch.Tensor, torch.Tensor]:
        per_pass = max(1, BRANCH_NUMBERS // (env.n_moves * model.decoder.n_views * model.decoder.view_dim))
        parts = [
            _branched_errors(model, env, targets, instances[lo : lo + per_pass], starts[lo : lo + per_pass], T, walk)
            for lo in range(0, len(instances), per_pass)
        ]
        errors = -torch.cat(parts) if parts else torch.zeros((0, env.n_moves), device=env.device)
        return errors, errors

    return judge


def _branched_errors(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    targets: torch.Tensor,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    walk: OpenLoop,
) -> torch.Tensor:
    """(N, M): the pasted completion error after view T of the episodes that follow ``walk`` to
    view T-1 and then take each move (:meth:`ActiveRecognizer.branch_states`); the M branches
    stand where a trajectory's steps stand in :func:`completion_errors`."""
    aggregates, cells, walked = model.branch_states(env, instances, starts, T, walk)  # (N, M, H), (N, M), (N, T-1)
    truth = episode_truth(env, targets, instances, starts)
    before = seen_views(walked, truth.frame)[:, -1:]  # (N, 1, V)
    seen = before | (truth.frame[:, None, :] == cells[:, :, None])
    proprio = env.proprio_cells(cells)[..., : model.spec.proprio_dim]
    with evaluation_mode(model):
        completion = model.decoder(aggregates, proprio)  # (N, M, V, D)
    return completion_errors(pasted(completion, truth, seen), truth)


# ------------------------------------------------------------------------------ epochs, validation


def decoded_views(config: CompletionConfig, env: ViewGridEnv, generator: torch.Generator) -> torch.Tensor | None:
    """The frame's views a training batch decodes: ``decoded_views`` of them drawn uniformly
    without replacement, the same for every episode and step of the batch (so each episode's
    error reductions compare the same views); None (every view, nothing drawn) at 0 or >= V."""
    n_views = env.n_elev * env.n_azim
    if not 0 < config.decoded_views < n_views:
        return None
    return torch.randperm(n_views, generator=generator, device=env.device)[: config.decoded_views]


def policy_options(policy: LookAroundConfig | None, teaching: bool) -> dict[str, float]:
    """The options of :func:`completion_loss` a learned policy's config sets (a walk: none)."""
    if policy is None:
        return {}
    return {
        "reward_scale": policy.reward_scale,
        "entropy": policy.entropy,
        "teacher": policy.teacher if teaching else 0.0,
    }


def completion_epoch(
    model: ActiveRecognizer,
    optimizer: torch.optim.Optimizer,
    env: ViewGridEnv,
    targets: torch.Tensor,
    config: CompletionConfig,
    T: int,
    generator: torch.Generator,
    informativeness: torch.Tensor | None = None,
    bonus_weight: float = 0.0,
) -> dict[str, Any]:
    """One epoch over the training scenes (see :func:`lar_cli.training.loop.training_batches`);
    ``informativeness`` (N, C) and ``bonus_weight``: the reward sidekick's (:func:`view_bonus`)."""
    model.train()
    sums = {"loss": 0.0, "reconstruction": 0.0, "reinforce": 0.0, "teacher": 0.0, "reward": 0.0, "critic": 0.0}
    errors = torch.zeros(T, device=env.device)
    moves = torch.zeros(env.n_moves, dtype=torch.long, device=env.device)
    policy = config if isinstance(config, LookAroundConfig) else None  # a walk has no actor options
    actor = list(model.actor.parameters()) if model.actor is not None else []
    teaching = policy is not None and policy.teacher > 0 and T > 1
    clip = policy.policy_clip if policy is not None else None
    n_batches = 0
    for instances, starts in training_batches(env, config, generator):
        traj = model.rollout(env, instances, starts, T, greedy=False, generator=generator)
        truth = episode_truth(env, targets, instances, starts)
        views = decoded_views(config, env, generator)
        taught = None
        if teaching:
            judge = completion_score(model, env, truth)
            taught = teacher_moves(model, env, instances, traj, judge, policy.teacher_candidates, generator)
        bonus = None
        if informativeness is not None and bonus_weight > 0 and T > 1:
            bonus = bonus_weight * view_bonus(informativeness, env, instances, traj.poses)
        losses = completion_loss(
            model, traj, truth, **policy_options(policy, teaching), teacher_moves=taught, bonus=bonus, views=views
        )
        sums["loss"] += sgd_step(optimizer, losses.total, actor, clip, n_batches + 1)
        n_batches += 1
        for key in ("reconstruction", "reinforce", "teacher", "reward", "critic"):
            sums[key] += getattr(losses, key)
        errors += losses.errors.mean(dim=0)
        moves += torch.bincount(traj.moves.reshape(-1), minlength=env.n_moves)
    n = max(n_batches, 1)
    record: dict[str, Any] = {key: value / n for key, value in sums.items()}
    record["train_error"] = (errors / n * 1000).tolist()
    record["move_hist"] = moves.tolist()
    return record


@torch.no_grad()
def completion_error_per_step(
    model: ActiveRecognizer,
    env: ViewGridEnv,
    targets: torch.Tensor,
    instances: torch.Tensor,
    starts: torch.Tensor,
    T: int,
    greedy: bool,
    generator: torch.Generator,
    policy: Any = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The error x 1000 after each step of every episode, seen views pasted in, (E, T), and the
    poses visited, (E, T, 2)."""
    errors, poses = [], []
    for lo in range(0, len(instances), EVAL_BATCH):
        idx, pose = instances[lo : lo + EVAL_BATCH], starts[lo : lo + EVAL_BATCH]
        completion, truth, visited = pasted_completions(model, env, targets, idx, pose, T, greedy, generator, policy)
        errors.append(completion_errors(completion, truth) * 1000)
        poses.append(visited)
    if not errors:
        return torch.zeros((0, T), device=env.device), torch.zeros((0, T, 2), dtype=torch.long, device=env.device)
    return torch.cat(errors), torch.cat(poses)


# --------------------------------------------------------------------------------------- fitting


def completion_spec(
    recipe: Recipe, config: CompletionConfig, env: ViewGridEnv, T: int, thumbnails: np.ndarray | None = None
) -> ModelSpec:
    """The look-around architecture: :func:`~lar_cli.training.loop.build_spec`'s, with no
    classifiers but a DECODER of every view, which reads the known pose coordinate
    (proprioception) unless a learned policy's ``proprio`` turns it off; it completes each view's
    pixels (h * w * C numbers) or its features (``target_dim``), as :func:`completion_target`
    says from the training split's ``thumbnails``."""
    proprio = not isinstance(config, ActorConfig) or config.proprio
    target = completion_target(config, thumbnails)
    pixels = thumbnails is not None and target == "pixels"
    return replace(
        build_spec(recipe, config, env, T),
        n_classes=0,
        proprio_dim=env.proprio_dim if proprio else 0,
        n_views=env.n_elev * env.n_azim,
        view_dim=int(np.prod(thumbnails.shape[3:])) if pixels else min(config.target_dim, env.feature_dim),
        target=target,
        critic=isinstance(config, LookAroundConfig) and config.baseline == "critic",
        decoder_width=config.decoder_width,
    )


def fit_completion(
    context: TrainContext,
    recipe: Recipe,
    T: int | None = None,
    informativeness_of: Callable[[ViewGridEnv, np.ndarray | None], torch.Tensor] | None = None,
) -> None:
    """Train a look-around model into ``context.run`` (``T``: its episode length, when it is not
    the run's, as for the one-view control), continuing from its last checkpoint if any;
    ``informativeness_of(env, thumbnails)``: a reward sidekick's view scores of the training scenes."""
    config = cast(CompletionConfig, context.config)
    T = context.T if T is None else T
    context = with_thumbnails(context)  # pixel targets: the splits' thumbnails (before anything starts)
    generator = start(context)
    env = ViewGridEnv(context.train, context.meta, device=context.device)
    val_env = ViewGridEnv(context.val, context.meta, device=context.device)
    model = ActiveRecognizer(completion_spec(recipe, config, env, T, context.train.views)).to(context.device)
    optimizer = make_optimizer(model, config)
    if not context.run.has_checkpoint("last"):  # a resumed run restores them
        model.sensor.set_standardisation(*view_statistics(context.train))
        fit_targets(model.decoder, context.train)
    state = resume(context, model, optimizer, generator)
    train_targets = grid_targets(model.decoder, env, context.train.views)
    val_targets = grid_targets(model.decoder, val_env, context.val.views)
    val_instances, val_starts = validation_episodes(context, val_env)
    informativeness = None if informativeness_of is None else informativeness_of(env, context.train.views)

    def train_one() -> dict[str, Any]:
        weight = sidekick_weight(config, state["epoch"]) if informativeness is not None else 0.0
        record = completion_epoch(model, optimizer, env, train_targets, config, T, generator, informativeness, weight)
        return record if informativeness is None else {**record, "sidekick_weight": weight}

    def validate(record: dict[str, Any], epoch: int) -> None:
        if recipe.policy == "open-loop" and searches_after(epoch + 1):  # the next epochs train on it
            judge = completion_judge(model, val_env, val_targets)
            record["open_loop"] = choose_open_loop(model, val_env, val_instances, val_starts, T, judge).tolist()
        episode_generator = torch.Generator(context.device).manual_seed(context.seed)
        errors, _ = completion_error_per_step(
            model, val_env, val_targets, val_instances, val_starts, T, True, episode_generator
        )
        record["val_error"] = errors.mean(dim=0).tolist()

    run_epochs(
        context,
        model,
        optimizer,
        generator,
        state,
        train_one,
        validate,
        ERROR,
    )
