"""The prior active approaches of Table 1: Transinformation, SeqDP, and the two together.

All three share per-pose classifiers (:mod:`lar_cli.methods.perpose`) and one agent, which
differs only by two switches:

* ``fuse`` (SeqDP, after Denzler & Brown 2002): the belief is the Bayesian fusion of every view
  seen so far, p(c | x_1..x_t) ∝ Π_i p(c | x_i, pose_i) / p(c)^(t-1) (views independent given
  the class). Without it (Transinformation, after Schiele & Crowley 1998) the belief and the
  answer are the current view's posterior alone.
* ``early_stop`` (Transinformation): the episode ends, keeping its answer and its pose, as soon
  as two consecutive views give the same hypothesis (arg-max class). The remaining steps of the
  rollout repeat it, so accuracy can still be read at every t.

The next view is chosen greedily among the moves the environment allows, maximising the
expected information gain about the class: the mutual information between the class and the
view at the candidate pose, taking the current belief as the class prior,
``H(b) - E[H(b')]`` with ``b' ∝ b · p(c | x', pose') / p(c)``. The expectation runs over what
the view could show: a class c with probability b_c, then a view of that class at that pose,
represented by the evidence pool (the posteriors of K training instances per class at every
pose, their own coordinates taken as world coordinates). The sum over classes is exact and
the views of a class are averaged, so the estimate is deterministic and every candidate move
of every episode is scored on the same evidence. A pose already visited has a gain of exactly
zero (its view is known), and its evidence is not fused twice.

It used to be a Monte Carlo estimate (32 pool instances drawn per episode and step in
proportion to the belief): gathering those draws' posteriors for every candidate move was
most of the methods' evaluation time. Averaging the pool exactly turns the work into one
matrix product per chunk of episodes over every pose at once (see :func:`expected_entropies`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, cast

import torch
import torch.nn.functional as F

from lar_cli.core.runs import RunDir
from lar_cli.env import ViewGridEnv
from lar_cli.methods import register
from lar_cli.methods.base import Method, Rollout
from lar_cli.methods.chance import class_prior
from lar_cli.methods.perpose import EvidencePool, PerPoseBank, build_pool, choose_pool, train_bank
from lar_cli.training.configs import PriorConfig
from lar_cli.training.context import TrainContext


def entropy(log_p: torch.Tensor) -> torch.Tensor:
    """Shannon entropy (nats) of log-distributions over the last axis (0 · log 0 taken as 0)."""
    p = log_p.exp()
    return -torch.where(p > 0, p * log_p, torch.zeros_like(p)).sum(-1)


def fuse(log_belief: torch.Tensor, log_view: torch.Tensor, log_prior: torch.Tensor) -> torch.Tensor:
    """Bayesian fusion of one more view: log of b · p(c | view) / p(c), renormalised."""
    return torch.log_softmax(log_belief + log_view - log_prior, dim=-1)


@dataclass
class PoseEvidence:
    """The evidence pool as the information criterion reads it: pose-major, computed once.

    For each pose p and pool instance n with posterior q = p(c | x_n, p): the likelihood ratio
    r = q / p(c) and r · log r over the classes, and the weight of the instance in its class's
    average at that pose (1 / the number of its class's instances with a view there; 0 where
    it has none). ``covered`` marks the classes with any evidence at a pose.
    """

    ratio: torch.Tensor  # (P, N, C)
    ratio_log_ratio: torch.Tensor  # (P, N, C)
    share: torch.Tensor  # (P, N)
    labels: torch.Tensor  # (N,)
    covered: torch.Tensor  # (P, C) float, 1 where the class has a view at the pose

    @classmethod
    def from_pool(cls, pool: EvidencePool, log_prior: torch.Tensor) -> PoseEvidence:
        log_ratio = (pool.log_post - log_prior).transpose(0, 1).contiguous()  # (P, N, C)
        ratio = log_ratio.exp()
        valid = pool.valid.T.to(ratio.dtype)  # (P, N)
        onehot = F.one_hot(pool.labels, len(log_prior)).to(ratio.dtype)  # (N, C)
        per_class = valid @ onehot  # (P, C): instances of each class with a view at each pose
        share = valid / per_class[:, pool.labels].clamp(min=1.0)
        return cls(ratio, ratio * log_ratio, share, pool.labels, (per_class > 0).to(ratio.dtype))


def expected_entropies(log_belief: torch.Tensor, evidence: PoseEvidence) -> tuple[torch.Tensor, torch.Tensor]:
    """Expected entropy after one more view, at every pose: (B, C) -> (P, B), and the belief
    mass of the classes with evidence there (P, B) that the expectation was taken over.

    With u = b · r the fused posterior is u / Σu, so its entropy is
    H = log Σu − (r · (b log b) + (r log r) · b) / Σu: three contractions over the classes,
    done for every pose and pool instance as two matrix products, instead of a fusion and an
    entropy per piece of evidence. The expectation weighs each instance by its class's belief
    over the number of that class's instances at the pose.
    """
    n_poses, n_pool, n_classes = evidence.ratio.shape
    belief = log_belief.exp()
    with_self_info = torch.cat([belief, torch.special.xlogy(belief, belief)]).T  # (C, 2B)
    total, cross = (evidence.ratio.reshape(-1, n_classes) @ with_self_info).reshape(n_poses, n_pool, 2, -1).unbind(2)
    own = (evidence.ratio_log_ratio.reshape(-1, n_classes) @ belief.T).reshape(n_poses, n_pool, -1)
    total = total.clamp(min=torch.finfo(total.dtype).tiny)
    after = torch.log(total) - (cross + own) / total  # (P, N, B)
    weight = evidence.share[:, :, None] * belief.T[evidence.labels][None]  # (P, N, B)
    return (after * weight).sum(1), evidence.covered @ belief.T


def expected_information_gain(log_belief: torch.Tensor, evidence: PoseEvidence) -> torch.Tensor:
    """The expected entropy reduction of a view at every pose, (B, C) -> (B, P).

    A pose where no class the belief holds possible has evidence gets a gain of zero.
    """
    expected, mass = expected_entropies(log_belief, evidence)
    gain = entropy(log_belief)[None, :] - expected / mass.clamp(min=torch.finfo(mass.dtype).tiny)
    return torch.where(mass > 0, gain, torch.zeros_like(gain)).T


class InformationGainAgent:
    """Looks where the expected information gain about the class is largest (batched)."""

    def __init__(
        self,
        bank: PerPoseBank,
        pool: EvidencePool,
        log_prior: torch.Tensor,
        fuse_views: bool,
        early_stop: bool,
        chunk: int = 256,
    ):
        self.bank, self.log_prior = bank, log_prior
        self.evidence = PoseEvidence.from_pool(pool, log_prior)
        self.fuse_views, self.early_stop, self.chunk = fuse_views, early_stop, chunk

    def information_gains(self, log_belief: torch.Tensor, target_cells: torch.Tensor) -> torch.Tensor:
        """(B, C) beliefs, (B, M) candidate cells -> (B, M) expected gains, in bounded chunks."""
        gains = [
            expected_information_gain(log_belief[lo : lo + self.chunk], self.evidence).gather(
                1, target_cells[lo : lo + self.chunk]
            )
            for lo in range(0, len(log_belief), self.chunk)
        ]
        return torch.cat(gains)

    def choose(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        cells: torch.Tensor,
        log_belief: torch.Tensor,
        visited: torch.Tensor,
    ) -> torch.Tensor:
        """The next cell of each episode, (B,): the allowed move of largest expected gain."""
        every_move = torch.arange(env.n_moves, device=env.device)
        targets = env.move_cells(cells[:, None], every_move)  # (B, M)
        gains = self.information_gains(log_belief, targets)
        gains = torch.where(visited.gather(1, targets), torch.zeros_like(gains), gains)
        gains = gains.masked_fill(~env.move_mask_cells(instances, cells), -torch.inf)
        return targets.gather(1, gains.argmax(dim=1, keepdim=True)).squeeze(1)

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        """Episodes of T steps. The policy is always the arg-max of the gain, and nothing is
        drawn at random (``greedy`` and ``generator`` are accepted for the common contract)."""
        batch, every = len(instances), torch.arange(len(instances), device=env.device)
        cells = env.cell(starts)
        visited = torch.zeros((batch, env.n_elev * env.n_azim), dtype=torch.bool, device=env.device)
        visited[every, cells] = True
        belief = self.bank.log_posteriors(env.observe_cells(instances, cells), cells)
        beliefs, path = [belief], [cells]
        running = torch.ones(batch, dtype=torch.bool, device=env.device)
        for _ in range(1, T):
            idx = running.nonzero().squeeze(1)
            if len(idx):
                old = belief[idx]
                new_cells = self.choose(env, instances[idx], cells[idx], old, visited[idx])
                view = self.bank.log_posteriors(env.observe_cells(instances[idx], new_cells), new_cells)
                if self.fuse_views:
                    fresh = ~visited[idx, new_cells]
                    view = torch.where(fresh[:, None], fuse(old, view, self.log_prior), old)
                if self.early_stop:
                    running[idx] = view.argmax(1) != old.argmax(1)
                visited[idx, new_cells] = True
                belief = belief.index_copy(0, idx, view)
                cells = cells.index_copy(0, idx, new_cells)
            beliefs.append(belief)
            path.append(cells)
        return Rollout(log_probs=torch.stack(beliefs, dim=1), poses=env.pose(torch.stack(path, dim=1)))


class PriorActiveMethod(Method):
    """Shared training and loading of the three rows; subclasses only set the two switches."""

    group = "prior"
    config_class = PriorConfig
    depends_on_T = False  # per-pose classifiers and an evidence pool: no episodes are trained
    fuse_views: ClassVar[bool]
    early_stop: ClassVar[bool]

    def train(self, context: TrainContext) -> None:
        config = cast(PriorConfig, context.config)  # the driver built it from config_class
        n_classes = len(context.meta.classes)
        bank = train_bank(
            context.run,
            context.train,
            context.val,
            n_classes,
            config,
            context.seed,
            context.device,
            context.quiet,
        )
        rows = choose_pool(context.train.labs, config.evidence_per_class, context.seed)
        pool = build_pool(bank, context.train, rows, n_classes)
        prior = class_prior(torch.from_numpy(context.train.labs), n_classes).clamp(min=1e-6)
        context.run.save_checkpoint(
            "best",
            {
                "bank": {k: v.cpu() for k, v in bank.state().items()},
                "pool": {k: v.cpu() for k, v in pool.state().items()},
                "pool_train_rows": torch.from_numpy(rows),
                "log_prior": torch.log(prior / prior.sum()),
            },
        )

    def load_agent(self, run: RunDir, device: str = "cpu") -> InformationGainAgent:
        run_config = run.read_config()
        config = PriorConfig.for_kind(str(run_config.get("kind", ""))).with_values(
            run_config.get("hparams", {}), str(run.config_path)
        )
        state = run.load_checkpoint("best", device=device)
        log_prior = state["log_prior"].float()
        return InformationGainAgent(
            bank=PerPoseBank.from_state(state["bank"], device),
            pool=EvidencePool.from_state(state["pool"], device),
            log_prior=log_prior,
            fuse_views=self.fuse_views,
            early_stop=self.early_stop,
            chunk=config.gain_chunk,
        )


@register
class Transinformation(PriorActiveMethod):
    name = "transinformation"
    label = "Transinformation"
    fuse_views = False
    early_stop = True


@register
class SeqDP(PriorActiveMethod):
    name = "seqdp"
    label = "SeqDP"
    fuse_views = True
    early_stop = False


@register
class TransinformationSeqDP(PriorActiveMethod):
    name = "transinformation-seqdp"
    label = "Transinformation + SeqDP"
    fuse_views = True
    early_stop = True
