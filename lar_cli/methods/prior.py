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
view at the candidate pose, the class distributed as the current belief b,
``H(b) - E[H(b')]`` with ``b' ∝ b · p(c | x', pose') / p(c)`` (p(c): the training set's class
frequencies). The expectation is estimated by
Monte Carlo: draw training instances in proportion to the belief (a class from b, then an
instance of it), read their posteriors at the candidate pose (the instance's own coordinates as
world coordinates), average the entropy after the update. The same draws serve every candidate
move of an episode (common random numbers), so moves are compared on the same samples. A pose
already visited has a gain of exactly zero (its view is known), and its evidence is not fused
twice.
"""

from __future__ import annotations

from typing import ClassVar, cast

import torch

from lar_cli.core.runs import RunDir
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Group, Method, Rollout
from lar_cli.methods.chance import class_frequencies
from lar_cli.methods.perpose import EvidencePool, PerPoseBank, build_pool, choose_pool, shared_bank
from lar_cli.methods.registry import register
from lar_cli.training.configs import PriorConfig
from lar_cli.training.context import TrainContext


def entropy(log_p: torch.Tensor) -> torch.Tensor:
    """Shannon entropy (nats) of log-distributions over the last axis."""
    return -(log_p.exp() * log_p).sum(-1)


def fuse(log_belief: torch.Tensor, log_view: torch.Tensor, log_freq: torch.Tensor) -> torch.Tensor:
    """Bayesian fusion of one more view: log of b · p(c | view) / p(c), renormalised (``log_freq``:
    log p(c), the class frequencies every view's posterior holds once)."""
    return torch.log_softmax(log_belief + log_view - log_freq, dim=-1)


def likelihood_terms(log_post: torch.Tensor, log_freq: torch.Tensor) -> torch.Tensor:
    """(..., C) log-posteriors -> (..., 2C): the ratio r = p(c | x) / p(c) and r · log r.

    These are all :func:`fused_entropies` needs of a piece of evidence, so the evidence pool is
    turned into them once, not at every step of every episode.
    """
    log_ratio = log_post - log_freq
    ratio = log_ratio.exp()
    return torch.cat([ratio, ratio * log_ratio], dim=-1)


def fused_entropies(log_belief: torch.Tensor, terms: torch.Tensor) -> torch.Tensor:
    """Entropy of ``fuse(belief, e)`` for K pieces of evidence per episode: (B, C), (B, K, 2C) -> (B, K).

    With u = b · r the fused posterior is u / Σu, so H = log Σu − Σ u log u / Σu, and
    Σ u log u = r · (b log b) + (r log r) · b. That is three contractions over the classes, two
    batched matrix products (r with b and b log b, r log r with b), instead of a log-softmax and
    an entropy per piece of evidence: the Monte Carlo estimate reads its samples once. The
    products are taken with the evidence as the right-hand operand (K columns, not K rows): BLAS
    runs a product with three long rows far faster than one with three short columns.
    """
    belief = log_belief.exp()
    ratio, ratio_log_ratio = terms.split(belief.shape[1], dim=-1)
    total, cross = torch.bmm(torch.stack([belief, belief * log_belief], dim=1), ratio.transpose(1, 2)).unbind(1)
    self_info = torch.bmm(belief[:, None, :], ratio_log_ratio.transpose(1, 2)).squeeze(1)
    return torch.log(total) - (cross + self_info) / total


def expected_information_gain(log_belief: torch.Tensor, terms: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Monte Carlo estimate of the entropy reduction of each candidate view, (B, M).

    ``log_belief`` (B, C); ``terms`` (B, M, S, 2C): :func:`likelihood_terms` of S sampled
    training instances at each of M candidate poses; ``weight`` (B, M, S): 1 where that view
    exists. A candidate none of whose samples has a view there gets a gain of zero.
    """
    batch, n_moves, n_samples, _ = terms.shape
    after = fused_entropies(log_belief, terms.reshape(batch, n_moves * n_samples, -1))
    after = after.reshape(batch, n_moves, n_samples)
    seen = weight.sum(-1)
    gain = entropy(log_belief)[:, None] - (after * weight).sum(-1) / seen.clamp(min=1.0)
    return torch.where(seen > 0, gain, torch.zeros_like(gain))


class InformationGainAgent:
    """Looks where the expected information gain about the class is largest (batched)."""

    def __init__(
        self,
        bank: PerPoseBank,
        pool: EvidencePool,
        log_freq: torch.Tensor,
        fuse_views: bool,
        early_stop: bool,
        mc_samples: int,
        chunk: int = 256,
        seed: int = 0,
    ):
        self.bank, self.pool, self.log_freq = bank, pool, log_freq
        self.terms = likelihood_terms(pool.log_post, log_freq).flatten(0, 1)  # (N * P, 2C)
        self.valid = pool.valid.flatten().to(self.terms.dtype)  # (N * P,)
        self.fuse_views, self.early_stop = fuse_views, early_stop
        self.mc_samples, self.chunk, self.seed = mc_samples, chunk, seed
        self._gathered = self.terms.new_empty((0, self.terms.shape[1]))  # reused by every chunk

    def _gather_terms(self, pool_rows: torch.Tensor) -> torch.Tensor:
        """The evidence terms of ``pool_rows`` (R, 2C), into one buffer reused from chunk to chunk.

        A chunk's terms are tens of MB (chunk x moves x draws x 2C floats): allocating them
        anew for every chunk of every step cost as much as the gathering itself (fresh pages
        each time), so the buffer grows once and is overwritten; its contents are consumed
        before the next chunk.
        """
        if len(self._gathered) < len(pool_rows):
            self._gathered = self.terms.new_empty((len(pool_rows), self.terms.shape[1]))
        return torch.index_select(self.terms, 0, pool_rows, out=self._gathered[: len(pool_rows)])

    def information_gains(
        self, log_belief: torch.Tensor, target_cells: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """(B, C) beliefs, (B, M) candidate cells -> (B, M) estimated gains."""
        gains = []
        for lo in range(0, len(log_belief), self.chunk):
            belief, targets = log_belief[lo : lo + self.chunk], target_cells[lo : lo + self.chunk]
            rows = self.pool.sample(belief.exp(), self.mc_samples, generator)[:, None, :]  # (b, 1, S)
            pool_rows = (rows * self.bank.n_poses + targets[:, :, None]).reshape(-1)  # (b * M * S,)
            terms = self._gather_terms(pool_rows).reshape(*targets.shape, self.mc_samples, -1)
            weight = self.valid.index_select(0, pool_rows).reshape(terms.shape[:-1])  # (b, M, S)
            gains.append(expected_information_gain(belief, terms, weight))
        return torch.cat(gains)

    def choose(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        cells: torch.Tensor,
        log_belief: torch.Tensor,
        visited: torch.Tensor,
        generator: torch.Generator,
    ) -> torch.Tensor:
        """The next cell of each episode, (B,): the allowed move of largest expected gain."""
        every_move = torch.arange(env.n_moves, device=env.device)
        targets = env.move_cells(cells[:, None], every_move)  # (B, M)
        gains = self.information_gains(log_belief, targets, generator)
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
        """Episodes of T steps. The policy is always the arg-max of the gain (``greedy`` is
        accepted for the common contract); the only randomness is the Monte Carlo draws."""
        if generator is None:
            generator = torch.Generator(device=env.device).manual_seed(self.seed)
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
                new_cells = self.choose(env, instances[idx], cells[idx], old, visited[idx], generator)
                view = self.bank.log_posteriors(env.observe_cells(instances[idx], new_cells), new_cells)
                if self.fuse_views:
                    fresh = ~visited[idx, new_cells]
                    view = torch.where(fresh[:, None], fuse(old, view, self.log_freq), old)
                if self.early_stop:
                    running[idx] = view.argmax(1) != old.argmax(1)
                visited[idx, new_cells] = True
                belief = belief.index_copy(0, idx, view)
                cells = cells.index_copy(0, idx, new_cells)
            beliefs.append(belief)
            path.append(cells)
        return Rollout(log_probs=torch.stack(beliefs, dim=1), poses=env.pose(torch.stack(path, dim=1)))


LOG_FREQ_KEY = "log_prior"  # the checkpoint's key of log p(c), the one every run has saved it under


class PriorActiveMethod(Method):
    """Shared training and loading of the three rows; subclasses only set the two switches."""

    group = Group.PRIOR
    config_class = PriorConfig
    depends_on_T = False  # per-pose classifiers and an evidence pool: no episodes are trained
    fuse_views: ClassVar[bool]
    early_stop: ClassVar[bool]

    def train(self, context: TrainContext) -> None:
        config = cast(PriorConfig, context.config)  # the driver built it from config_class
        n_classes = len(context.meta.classes)
        bank = shared_bank(context, config)
        rows = choose_pool(context.train.labs, config.mc_pool_per_class, context.seed)
        pool = build_pool(bank, context.train, rows, n_classes)
        frequencies = class_frequencies(torch.from_numpy(context.train.labs), n_classes).clamp(min=1e-6)
        context.run.save_checkpoint(
            "best",
            {
                "bank": {k: v.cpu() for k, v in bank.state().items()},
                "pool": {k: v.cpu() for k, v in pool.state().items()},
                "pool_train_rows": torch.from_numpy(rows),
                LOG_FREQ_KEY: torch.log(frequencies / frequencies.sum()),
            },
        )

    def load_agent(self, run: RunDir, device: str = "cpu") -> InformationGainAgent:
        run_config = run.read_config()
        config = PriorConfig.for_kind(str(run_config.get("kind", ""))).with_values(
            run_config.get("hparams", {}), str(run.config_path)
        )
        state = run.load_checkpoint("best", device=device)
        log_freq = state[LOG_FREQ_KEY].float()
        return InformationGainAgent(
            bank=PerPoseBank.from_state(state["bank"], device),
            pool=EvidencePool.from_state(state["pool"], len(log_freq), device),
            log_freq=log_freq,
            fuse_views=self.fuse_views,
            early_stop=self.early_stop,
            mc_samples=config.mc_samples,
            chunk=config.mc_chunk,
            seed=int(run_config.get("seed", 0)),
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
