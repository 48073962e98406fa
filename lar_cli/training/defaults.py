"""Hyper-parameter defaults of the neural methods, per dataset kind, and what they mean.

Values follow the paper and the group's later public code (SGD lr 7e-3, momentum 0.9, weight
decay 5e-3, batch 32, hidden 256, lambda 1.5, policy gradient-norm clip 10), with the epoch
budget chosen so that a run on the small built-in benchmark takes seconds. GERMS-like data
(one degree of freedom, few instances) gets the "more aggressive regularisation" the paper
says it needed.
"""

from __future__ import annotations

from typing import Any

from lar_cli.data.viewgrid import ViewGridMeta
from lar_cli.errors import LarError
from lar_cli.models.parts import ACTOR_HEADS, CELLS
from lar_cli.training.objective import BASELINES

KINDS = ("sun360", "germs")

# Every neural method: optimisation, early stopping, the sensor.
BASE: dict[str, Any] = {
    "hidden": 256,  # width of s_t and a_t
    "motion_dim": 16,  # width of the sensor's motion pipeline
    "dropout": 0.0,  # after the sensor's merge layer
    "view_dropout": 0.0,  # on the input feature vector
    "lr": 7e-3,
    "momentum": 0.9,
    "weight_decay": 5e-3,
    "batch_size": 32,
    "max_epochs": 60,
    "min_epoch_episodes": 2048,  # small datasets repeat passes (fresh starts) up to this per epoch
    "standardise": True,  # standardise views with the training split's statistics (see Sensor)
    "patience": 12,  # stop after this many epochs without a better validation accuracy at T
    "val_starts": 16,  # random start poses per validation instance (fixed for the whole run)
    "threads": 1,  # torch intra-op threads (0: torch's default); see benchmarks/README_train.md
}
# Methods with a recurrent memory.
MEMORY: dict[str, Any] = {"cell": "rnn"}
# Methods with a learned policy (ACTOR + REINFORCE).
POLICY: dict[str, Any] = {
    "actor_head": "softmax",
    "actor_norm": True,  # LayerNorm on the actor's input; False is the paper's plain linear actor
    "proprio": True,  # append proprioception to ACTOR's (and LOOKAHEAD's) input
    "policy_clip": 10.0,  # gradient-norm clip on the actor's weights
    "reward_scale": 1.0,  # multiplies the REINFORCE reward R = R_c(y_T) - baseline
    "baseline": "batch",  # leave-one-out batch mean (see objective.py); "majority": the paper's
}
# The look-ahead variant.
LOOKAHEAD: dict[str, Any] = {
    "lambda": 1.5,
    "detach_target": True,  # stop-gradient on the forecast's target a_{t+1} (see objective.py)
}

PER_KIND: dict[str, dict[str, Any]] = {
    "sun360": {},
    "germs": {"dropout": 0.5, "view_dropout": 0.2},
}


def dataset_kind(meta: ViewGridMeta) -> str:
    """"germs" for a one-axis grid (a turntable), "sun360" for a two-axis one.

    A file may say so itself with ``extra["kind"]``; otherwise the grid's shape decides.
    """
    kind = meta.extra.get("kind")
    if kind in KINDS:
        return str(kind)
    return "germs" if 1 in meta.grid.shape else "sun360"


def neural_defaults(kind: str, memory: bool, policy: bool, lookahead: bool) -> dict[str, Any]:
    """The defaults of one neural method: only the keys that mean something for it."""
    config = dict(BASE)
    for wanted, group in ((memory, MEMORY), (policy, POLICY), (lookahead, LOOKAHEAD)):
        if wanted:
            config.update(group)
    config.update({k: v for k, v in PER_KIND.get(kind, {}).items() if k in config})
    return config


# Options whose value must be one of a few names; "none" is the single-view net's own cell.
CHOICES: dict[str, tuple[str, ...]] = {
    "cell": tuple(c for c in CELLS if c != "none"),
    "actor_head": ACTOR_HEADS,
    "baseline": BASELINES,
}
POSITIVE = ("hidden", "batch_size", "max_epochs", "min_epoch_episodes", "val_starts", "policy_clip")
NON_NEGATIVE = ("lr", "motion_dim", "momentum", "weight_decay", "patience", "threads", "lambda")
PROBABILITIES = ("dropout", "view_dropout")


def check_neural_config(hparams: dict[str, Any]) -> None:
    """A one-line error listing every option value the network or the loop cannot use."""
    bad = [f"{k}={hparams[k]!r} (choose from {', '.join(v)})"
           for k, v in CHOICES.items() if k in hparams and hparams[k] not in v]  # fmt: skip
    bad += [f"{k}={hparams[k]} (must be > 0)" for k in POSITIVE if k in hparams and not hparams[k] > 0]
    bad += [f"{k}={hparams[k]} (must be >= 0)" for k in NON_NEGATIVE if k in hparams and not hparams[k] >= 0]
    bad += [f"{k}={hparams[k]} (must be in [0, 1))" for k in PROBABILITIES if not 0 <= hparams[k] < 1]
    if "batch_size" in hparams and hparams["batch_size"] == 1:
        bad.append("batch_size=1 (BatchNorm needs at least 2 episodes per batch)")
    if bad:
        raise LarError(f"bad option {', '.join(bad)}")
