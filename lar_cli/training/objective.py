"""The hybrid objective of the paper: per-step softmax loss + REINFORCE + look-ahead loss
(and, on request, a one-step teacher's cross-entropy for the policy: lar_cli.training.teacher).

Three pitfalls of public REINFORCE-attention code are avoided here on purpose: the REINFORCE
term sums log pi over the steps of an episode (not a mean that shrinks it by T-1); the log
probability is that of the distribution actually sampled (the actor returns it after masking
and normalisation); and the baseline is made of rewards alone (by default the paper's fixed
majority-class reward; the leave-one-out mean reward of the batch on request), so no gradient
can reach it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import torch
import torch.nn.functional as F

from lar_cli.models import ActiveRecognizer, Trajectory
from lar_cli.training.configs import BASELINES, LookaheadConfig, NeuralConfig, PolicyConfig


def scale_grad(x: torch.Tensor, scale: float) -> torch.Tensor:
    """Let ``x`` pass unchanged but scale the gradient that flows back through it by ``scale``.

    ``x - x.detach()`` is exactly zero but carries the gradient, so the value is exactly ``x``.
    """
    return x.detach() + scale * (x - x.detach())


def imitation_loss(traj: Trajectory, moves: torch.Tensor | None) -> torch.Tensor:
    """The one-step teacher's term: the policy's cross-entropy toward the teacher's ``moves``
    (B, T-1), summed over the choices, averaged over the episodes (lar_cli.training.teacher)."""
    if moves is None:
        raise ValueError("a teacher weight needs the teacher's moves")
    return -traj.choice_log_probs.gather(2, moves[..., None])[..., 0].sum(dim=1).mean()


def reward_baseline(correct: torch.Tensor, labels: torch.Tensor, majority: int, baseline: str) -> torch.Tensor:
    """The per-episode baseline b subtracted from the 0/1 reward (never receives gradients)."""
    if baseline == "majority":
        return (labels == majority).float()
    if baseline == "batch":
        hits = correct.float()
        return (hits.sum() - hits) / max(len(hits) - 1, 1)
    raise ValueError(f"baseline must be one of {BASELINES}, not {baseline!r}")


Family = TypeVar("Family", bound=NeuralConfig)


def _options(config: NeuralConfig, family: type[Family], term: str) -> Family:
    """``config`` as the family whose options a term of the loss reads: a model has the part
    (an ACTOR, a LOOKAHEAD) only when its method's recipe has that family's config."""
    if not isinstance(config, family):
        raise TypeError(f"{term} needs a {family.__name__}, not a {type(config).__name__}")
    return config


@dataclass
class Losses:
    """One batch's losses (the total is what is back-propagated) and per-step correctness."""

    total: torch.Tensor
    softmax: float
    reinforce: float
    lookahead: float
    teacher: float  # the teacher's cross-entropy, summed over the choices (0 without a teacher)
    reward: float  # mean REINFORCE reward of the batch
    correct: torch.Tensor  # (B, T) bool: arg-max after each step equals the label


def hybrid_loss(
    model: ActiveRecognizer,
    traj: Trajectory,
    labels: torch.Tensor,
    majority: int,
    config: NeuralConfig,
    teacher_moves: torch.Tensor | None = None,
) -> Losses:
    """SM + RL + lambda * LA for one batch of training episodes.

    - SM: cross-entropy of each step's own classifier, summed over the T steps.
    - RL (learned policy only): R = R_c(y_T) - b per episode, the loss
      -sum_t log pi(m_t | a_{t-1}) * R; through a_{t-1} it also trains AGGREGATOR and SENSOR.
      Its options are ``config``'s (a :class:`PolicyConfig`): ``baseline`` "majority" is the
      paper's b = R_c(majority class); "batch" is the mean reward of the *other* episodes of the
      batch (leave-one-out, so still unbiased), which
      keeps R centred once the agent is far better than the majority class (see
      docs/training.md: with the fixed baseline nearly every sampled move is reinforced).
      ``entropy`` > 0 adds -entropy * sum_t H(pi_t), the usual entropy bonus of policy-gradient
      methods: with a 0/1 reward REINFORCE only ever pushes up the moves it happened to take,
      and the policy turned deterministic before the recogniser could tell good views from bad
      (docs/training.md).
      ``teacher`` > 0 adds teacher * CE, the cross-entropy of the policy at each choice toward
      ``teacher_moves`` (B, T-1), summed over the choices (lar_cli.training.teacher): a signal
      for every choice, where the reward only says whether the episode ended right.
    - LA (look-ahead only): cosine distance between LOOKAHEAD's forecast of a_{t+1} and the
      actual a_{t+1}, t = 1..T-1, summed. LOOKAHEAD learns from it at full weight, while
      AGGREGATOR and SENSOR receive it scaled by lambda (the paper's Delta W = ... + lambda
      Delta W^LA), done with a gradient-scaling op rather than by scaling the loss. Its options
      are ``config``'s (a :class:`LookaheadConfig`: ``lam``, ``detach_target``).
      ``detach_target`` stops the gradient at the target a_{t+1}. The group's later code did
      not, but then the cheapest way to lower the loss is to make every aggregate point the
      same way (a self-prediction collapse, as in BYOL without its stop-gradient): on the
      built-in benchmark the aggregates stopped carrying new views and accuracy at T fell.
    """
    logits = model.classify(traj)  # (B, T, C)
    steps = logits.shape[1]
    softmax = F.cross_entropy(
        logits.reshape(-1, logits.shape[-1]), labels.repeat_interleave(steps), reduction="sum"
    ) / len(labels)
    correct = logits.detach().argmax(dim=2) == labels[:, None]
    total = softmax
    reinforce = lookahead = imitation = reward_mean = 0.0
    if traj.move_log_probs is not None:
        policy_config = _options(config, PolicyConfig, "a learned policy's REINFORCE term")
        baseline = reward_baseline(correct[:, -1], labels, majority, policy_config.baseline)
        reward = (correct[:, -1].float() - baseline) * policy_config.reward_scale
        rl = -(traj.move_log_probs.sum(dim=1) * reward).mean()
        total = total + rl
        if policy_config.entropy:
            total = total - policy_config.entropy * traj.entropy.sum(dim=1).mean()
        reinforce, reward_mean = float(rl.detach()), float(reward.mean())
        if policy_config.teacher:
            ce = imitation_loss(traj, teacher_moves)
            total = total + policy_config.teacher * ce
            imitation = float(ce.detach())
    if model.lookahead is not None and steps > 1:
        lookahead_config = _options(config, LookaheadConfig, "LOOKAHEAD's forecast term")
        trunk = scale_grad(traj.aggregates, lookahead_config.lam)
        forecast = model.forecast(traj, trunk)
        target = traj.aggregates[:, 1:].detach() if lookahead_config.detach_target else trunk[:, 1:]
        la = (1.0 - F.cosine_similarity(forecast, target, dim=-1)).sum(dim=1).mean()
        total = total + la
        lookahead = float(la.detach())
    return Losses(total, float(softmax.detach()), reinforce, lookahead, imitation, reward_mean, correct)
