"""A bank of per-pose classifiers: p(class | view, pose) for every grid position.

The prior active methods (Schiele & Crowley 1998; Denzler & Brown 2002) reason about what each
*pose* of a known object tells them, so they need one classifier per grid position, trained on
the training instances' views at that position (an instance's own pose indices are taken as
world coordinates, as the paper did). All P = n_elev * n_azim classifiers are softmax regressions
held in one (P, F, C) weight tensor and trained together with batched matrix products: one
optimiser step updates every pose, and each pose keeps the epoch with its own best validation
log-loss (the posteriors are fused and fed into entropies, so calibration is what matters, not
only accuracy).

This module also builds the *evidence pool*: the posteriors of a class-balanced sample of
training instances at every pose. The Monte Carlo information estimate only ever looks at those
posteriors, so the pool replaces the training features at test time (a few MB instead of GB).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from lar_cli import __version__
from lar_cli.core.locks import exclusive_lock
from lar_cli.core.progress import progress
from lar_cli.core.provenance import atomic_path
from lar_cli.core.runs import RunDir
from lar_cli.data.statistics import view_statistics
from lar_cli.data.viewgrid import SplitData
from lar_cli.training.configs import PriorConfig
from lar_cli.training.context import TrainContext

_INSTANCE_CHUNK = 64  # instances per batched forward pass when only inference is needed


def _valid_views(split: SplitData) -> np.ndarray:
    """(N, P) bool: which views of a split exist (all of them when the file has no mask)."""
    n, n_elev, n_azim = split.feats.shape[:3]
    if split.valid is None:
        return np.ones((n, n_elev * n_azim), dtype=bool)
    return split.valid.reshape(n, n_elev * n_azim)


def _views(split: SplitData, rows: np.ndarray, device: torch.device) -> torch.Tensor:
    """The float32 features of some instances at every pose, pose-major (P, B, F).

    Pose-major is the layout the bank's batched matrix product reads; converting from the
    file's float16 and transposing happen in the same single copy.
    """
    chunk = torch.from_numpy(split.feats[rows]).to(device)
    chunk = chunk.reshape(len(rows), -1, chunk.shape[-1])
    return torch.empty((chunk.shape[1], len(rows), chunk.shape[2]), device=device).copy_(chunk.transpose(0, 1))


@dataclass
class PerPoseBank:
    """P softmax classifiers over standardised features, one per grid position."""

    weight: torch.Tensor  # (P, F, C)
    bias: torch.Tensor  # (P, C)
    mean: torch.Tensor  # (F,)
    std: torch.Tensor  # (F,)

    @property
    def n_poses(self) -> int:
        return int(self.weight.shape[0])

    def logits_all_poses(self, views: torch.Tensor) -> torch.Tensor:
        """(P, B, F) views of whole instances -> (P, B, C) logits: ((x - mean) / std) W + b.

        The standardisation is folded into the weights (W / std, b - (mean / std) W), a (P, F, C)
        tensor, so the far larger views are read once by one batched product and never rewritten.
        """
        scaled = self.weight / self.std[:, None]
        shift = self.bias - torch.einsum("f,pfc->pc", self.mean, scaled)
        return torch.baddbmm(shift[:, None, :], views, scaled)

    def log_posteriors(self, feats: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """log p(class | view, pose) for single views, (B, F) at (B,) cells -> (B, C).

        Episodes are sorted by pose and each pose's contiguous block gets one matrix product
        (at most P of them however large B is), so no per-episode copy of a (F, C) weight
        matrix is ever made.
        """
        order = torch.argsort(cells)
        present, counts = torch.unique_consecutive(cells[order], return_counts=True)
        blocks = ((feats[order] - self.mean) / self.std).split(counts.tolist())
        logits = torch.cat([block @ self.weight[c] + self.bias[c] for block, c in zip(blocks, present.tolist())])
        out = torch.empty_like(logits)
        out[order] = torch.log_softmax(logits, dim=-1)
        return out

    def state(self) -> dict[str, torch.Tensor]:
        return {"weight": self.weight, "bias": self.bias, "mean": self.mean, "std": self.std}

    @classmethod
    def from_state(cls, state: dict[str, torch.Tensor], device: str | torch.device = "cpu") -> PerPoseBank:
        return cls(**{k: state[k].to(device).float() for k in ("weight", "bias", "mean", "std")})


# -------------------------------------------------------------------------------------- training


def _masked_pose_nll(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-pose sum of the log-loss over existing views: (P, B, C), (B,), (P, B) -> (P,)."""
    n_poses, batch, n_classes = logits.shape
    nll = F.cross_entropy(logits.reshape(-1, n_classes), labels.repeat(n_poses), reduction="none").reshape(
        n_poses, batch
    )
    return (nll * mask).sum(dim=1)


def evaluate_bank(bank: PerPoseBank, split: SplitData, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pose mean log-loss and accuracy on a split, (P,) each (NaN where a pose has no view)."""
    valid = _valid_views(split)
    nll = torch.zeros(bank.n_poses, device=device)
    correct = torch.zeros_like(nll)
    count = torch.zeros_like(nll)
    with torch.no_grad():
        for lo in range(0, len(split), _INSTANCE_CHUNK):
            rows = np.arange(lo, min(lo + _INSTANCE_CHUNK, len(split)))
            labels = torch.from_numpy(split.labs[rows]).to(device)
            mask = torch.from_numpy(valid[rows]).to(device).T.float()
            logits = bank.logits_all_poses(_views(split, rows, device))
            nll += _masked_pose_nll(logits, labels, mask)
            correct += ((logits.argmax(-1) == labels).float() * mask).sum(1)
            count += mask.sum(1)
    return nll / count, correct / count


def _class_log_frequencies(labels: np.ndarray, valid: np.ndarray, n_classes: int) -> torch.Tensor:
    """(P, C) log class frequencies among each pose's existing views: the bias a classifier
    starts from. A pose without training views keeps the (Laplace-smoothed) overall frequencies,
    so it answers with them and adds no evidence when fused."""
    onehot = np.eye(n_classes)[labels]  # (N, C)
    overall = (onehot.sum(0) + 1.0) / (len(labels) + n_classes)
    counts = valid.T.astype(np.float64) @ onehot + 1e-3 * overall  # (P, C)
    return torch.from_numpy(np.log(counts / counts.sum(1, keepdims=True))).float()


def train_bank(
    run: RunDir,
    train: SplitData,
    val: SplitData,
    n_classes: int,
    config: PriorConfig,
    seed: int,
    device: str = "cpu",
    quiet: bool = False,
) -> PerPoseBank:
    """Train every pose's classifier at once (Adam on mean log-loss + L2), resumably.

    After each epoch the state goes to ``run``'s ``last`` checkpoint and a record to its
    metrics log; a killed run resumes from the last finished epoch. The epoch order of each
    epoch comes from ``seed + epoch``, so a resumed run takes the same path as an unbroken one.
    Training stops after ``epochs`` or when no pose's validation log-loss improved for
    ``patience`` epochs; each pose keeps its own best epoch.
    """
    dev = torch.device(device)
    train_valid, val_n = _valid_views(train), len(val)
    if run.has_checkpoint("last"):
        state = run.load_checkpoint("last", device=device)
        run.truncate_metrics(int(state["epoch"]))
    else:
        mean, std = view_statistics(train)  # standardised, one learning rate fits every feature scale
        n_poses, feat_dim = train_valid.shape[1], train.feats.shape[-1]
        state = {
            "epoch": 0,
            "stale": 0,
            "weight": torch.zeros((n_poses, feat_dim, n_classes)),
            "bias": _class_log_frequencies(train.labs, train_valid, n_classes),
            "mean": mean,
            "std": std.clamp_min(1e-6),
            "best_nll": torch.full((n_poses,), math.inf),
            "optimizer": None,
        }
        state["best_weight"], state["best_bias"] = state["weight"].clone(), state["bias"].clone()
    bank = PerPoseBank.from_state(state, dev)
    bank.weight.requires_grad_(True)
    bank.bias.requires_grad_(True)
    optimizer = torch.optim.Adam([bank.weight, bank.bias], lr=config.lr, fused=True)  # one kernel, not ten per step
    if state["optimizer"] is not None:
        optimizer.load_state_dict(state["optimizer"])
    best = PerPoseBank(state["best_weight"].to(dev), state["best_bias"].to(dev), bank.mean, bank.std)
    best_nll = state["best_nll"].to(dev)
    first_epoch, stale = int(state["epoch"]), int(state["stale"])
    batch_size, l2 = config.batch_size, config.l2

    for epoch in progress(range(first_epoch, config.epochs), desc="per-pose classifiers", quiet=quiet):
        if stale >= config.patience:
            break
        started = time.perf_counter()
        order = torch.randperm(len(train), generator=torch.Generator().manual_seed(seed + epoch)).numpy()
        total = 0.0
        for lo in range(0, len(order), batch_size):
            rows = np.sort(order[lo : lo + batch_size])
            labels = torch.from_numpy(train.labs[rows]).to(dev)
            mask = torch.from_numpy(train_valid[rows]).to(dev).T.float()  # (P, B)
            logits = bank.logits_all_poses(_views(train, rows, dev))
            pose_loss = _masked_pose_nll(logits, labels, mask) / mask.sum(1).clamp(min=1.0)
            loss = pose_loss.sum() + 0.5 * l2 * (bank.weight**2).sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total += float(pose_loss.detach().mean()) * len(rows)
        if val_n:
            val_nll, val_acc = evaluate_bank(bank, val, dev)
        else:  # no validation split: every pose keeps its latest epoch
            val_nll = val_acc = torch.full_like(best_nll, math.nan)
        better = val_nll < best_nll  # False where NaN (a pose without validation views)
        improved = better | torch.isnan(val_nll)
        with torch.no_grad():
            best.weight[improved] = bank.weight[improved]
            best.bias[improved] = bank.bias[improved]
            best_nll = torch.where(better, val_nll, best_nll)
        stale = 0 if bool(better.any()) or not val_n else stale + 1
        run.save_checkpoint(
            "last",
            {
                "epoch": epoch + 1,
                "stale": stale,
                "weight": bank.weight.detach().cpu(),
                "bias": bank.bias.detach().cpu(),
                "mean": bank.mean.cpu(),
                "std": bank.std.cpu(),
                "best_weight": best.weight.cpu(),
                "best_bias": best.bias.cpu(),
                "best_nll": best_nll.cpu(),
                "optimizer": optimizer.state_dict(),
            },
        )
        run.append_metrics(
            {
                "epoch": epoch + 1,
                "train_loss": total / len(train),
                "val_nll": float(val_nll.nanmean()),
                "val_view_acc": float(val_acc.nanmean()),  # mean over poses, one view each
                "poses_improved": int(improved.sum()),
                "seconds": time.perf_counter() - started,
            }
        )
    return PerPoseBank(best.weight.detach(), best.bias.detach(), best.mean, best.std)


BANK_SETTINGS = ("lr", "l2", "epochs", "patience", "batch_size")  # the PriorConfig fields train_bank reads


def bank_key(data_sha256: str, n_classes: int, config: PriorConfig, seed: int, device: str) -> str:
    """What a trained bank depends on, as a file name: the data, the settings :func:`train_bank`
    reads, the seed and the device (and lar's and torch's versions, whose code trains it)."""
    identity = {
        "data_sha256": data_sha256,
        "n_classes": n_classes,
        "seed": seed,
        "device": device,
        "settings": {name: getattr(config, name) for name in BANK_SETTINGS},
        "lar": __version__,
        "torch": torch.__version__,
    }
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:32]


def shared_bank(context: TrainContext, config: PriorConfig) -> PerPoseBank:
    """:func:`train_bank` of a run, once for every run that shares its ``shared_dir`` and key.

    Transinformation, SeqDP and the two together train the very same per-pose classifiers (only
    their agents differ), so within one reproduction the first run of a seed trains them and the
    others copy them and the epochs' metrics from ``shared_dir``: identical banks, a third of
    the training. A lock makes a second run with the same key wait for the first instead of
    training in parallel. Without ``shared_dir`` (a lone ``lar train``) it is plain
    :func:`train_bank`.
    """
    run, device, n_classes = context.run, context.device, len(context.meta.classes)
    train = functools.partial(
        train_bank, run, context.train, context.val, n_classes, config, context.seed, device, context.quiet
    )
    if context.shared_dir is None:
        return train()
    key = bank_key(context.data_sha256, n_classes, config, context.seed, device)
    entry = context.shared_dir / f"perpose-{key}.pt"
    with exclusive_lock(entry.with_suffix(".lock")):
        if entry.is_file():
            state = torch.load(entry, map_location=device, weights_only=True)
            run.truncate_metrics(0)  # a partial bank of this run's own is superseded
            for record in state["metrics"]:
                run.append_metrics({**record, "shared_bank": entry.name})
            return PerPoseBank.from_state(state["bank"], device)
        bank = train()
        with atomic_path(entry) as tmp:
            torch.save({"bank": {k: v.cpu() for k, v in bank.state().items()}, "metrics": run.read_metrics()}, tmp)
    return bank


# --------------------------------------------------------------------------------- evidence pool


@dataclass
class EvidencePool:
    """Per-pose posteriors of training instances, sorted by class: the Monte Carlo samples.

    Sampling "a training instance in proportion to the current belief" is done as: draw a class
    from the belief, then one of the pool's instances of that class uniformly. That makes the
    class balance of the pool irrelevant, so a few instances per class suffice.
    """

    log_post: torch.Tensor  # (N, P, C) log p(class | view of instance n at pose p, p)
    valid: torch.Tensor  # (N, P) bool: the view exists
    labels: torch.Tensor  # (N,) long, sorted ascending
    class_start: torch.Tensor  # (C,) long: first pool row of each class
    class_count: torch.Tensor  # (C,) long: pool rows of each class

    @classmethod
    def from_labels(
        cls, log_post: torch.Tensor, valid: torch.Tensor, labels: torch.Tensor, n_classes: int
    ) -> EvidencePool:
        order = torch.argsort(labels, stable=True)
        labels = labels[order]
        count = torch.bincount(labels, minlength=n_classes)
        start = torch.cumsum(count, 0) - count
        return cls(log_post[order].float(), valid[order], labels, start, count)

    def sample(self, belief: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
        """(B, C) class probabilities -> (B, n) pool rows drawn in proportion to the belief."""
        present = (self.class_count > 0).to(belief.dtype)
        weights = belief * present
        weights = torch.where(weights.sum(1, keepdim=True) > 0, weights, present.expand_as(weights))
        classes = torch.multinomial(weights, n, replacement=True, generator=generator)
        offset = torch.rand(classes.shape, generator=generator, device=belief.device)
        count = self.class_count[classes]
        return self.class_start[classes] + (offset * count).long().clamp(max=count - 1)

    def state(self) -> dict[str, torch.Tensor]:
        """Stored as float16 log-posteriors (clamped so no -inf is rounded into the file)."""
        return {"log_post": self.log_post.clamp(min=-60.0).half(), "valid": self.valid, "labels": self.labels}

    @classmethod
    def from_state(
        cls, state: dict[str, torch.Tensor], n_classes: int, device: str | torch.device = "cpu"
    ) -> EvidencePool:
        return cls.from_labels(
            state["log_post"].to(device), state["valid"].to(device), state["labels"].to(device), n_classes
        )


def choose_pool(labels: np.ndarray, per_class: int, seed: int) -> np.ndarray:
    """Row indices of at most ``per_class`` training instances of each class (all when <= 0)."""
    rng = np.random.default_rng(seed)
    rows = [
        np.sort(rng.permutation(np.flatnonzero(labels == c))[: per_class if per_class > 0 else None])
        for c in np.unique(labels)
    ]
    return np.sort(np.concatenate(rows))


def build_pool(bank: PerPoseBank, train: SplitData, rows: np.ndarray, n_classes: int) -> EvidencePool:
    """The bank's posteriors for the chosen training instances at every pose."""
    device = bank.weight.device
    parts = []
    with torch.no_grad():
        for lo in range(0, len(rows), _INSTANCE_CHUNK):
            chunk = rows[lo : lo + _INSTANCE_CHUNK]
            parts.append(torch.log_softmax(bank.logits_all_poses(_views(train, chunk, device)), -1).transpose(0, 1))
    log_post = torch.cat(parts) if parts else torch.zeros((0, bank.n_poses, n_classes))
    valid = torch.from_numpy(_valid_views(train)[rows]).to(device)
    return EvidencePool.from_labels(log_post, valid, torch.from_numpy(train.labs[rows]).to(device), n_classes)
