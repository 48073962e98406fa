"""The five modules of the active recognition network (names and sizes as in the paper).

Each module is small and knows nothing about episodes; :mod:`lar_cli.models.recognizer` wires
them into a batched rollout. Sizes default to the paper's SUN360 architecture figure.
"""

from __future__ import annotations

import torch
from torch import nn

CELLS = ("rnn", "lstm", "none")
ACTOR_HEADS = ("softmax", "clamp")


class Sensor(nn.Module):
    """SENSOR: fuse the view's features with the motion that led to it into one vector s_t.

    The motion pipeline is what lets a pose-agnostic feature vector be placed relative to the
    previous views; a single-view classifier builds the sensor without it (``motion_dim=0``).
    The paper's merge, Linear(concat(view, motion)), is computed as Linear_v(view) +
    Linear_m(motion) (the same function): the view needs no gradient, so this skips the
    backward product into the 1024-wide input, about a fifth of a training step's FLOPs.
    Motions come from a small discrete set, so a rollout computes the motion pipeline once
    for every move (:meth:`motion_table`) and each step looks its row up.

    Views are standardised first with the training split's per-dimension mean and spread
    (buffers, saved with the weights): backbones differ wildly in scale (HOG cells are ~0.1,
    CNN pool outputs ~1), and plain SGD with one learning rate only works on a known scale.
    """

    def __init__(self, feature_dim: int, hidden: int, motion_dim: int, dropout: float, view_dropout: float):
        super().__init__()
        self.register_buffer("feat_mean", torch.zeros(feature_dim))
        self.register_buffer("feat_scale", torch.ones(feature_dim))
        self.view_dropout = nn.Dropout(view_dropout) if view_dropout else nn.Identity()
        self.view = nn.Linear(feature_dim, hidden)
        if motion_dim:
            self.motion = nn.Sequential(nn.Linear(2, motion_dim), nn.ReLU(), nn.Linear(motion_dim, hidden, bias=False))
        else:
            self.motion = None
        self.merge = nn.Sequential(
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.BatchNorm1d(hidden),
            nn.Dropout(dropout) if dropout else nn.Identity(),
        )

    def set_standardisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Use these per-dimension statistics of the training views from now on."""
        self.feat_mean.copy_(mean)
        self.feat_scale.copy_(1.0 / std.clamp_min(1e-6))

    def motion_table(self, motions: torch.Tensor) -> torch.Tensor | None:
        """The motion pipeline's output for "no motion" (row 0) and every move (rows 1..M)."""
        if self.motion is None:
            return None
        vectors = torch.cat([motions.new_zeros((1, 2)), motions], dim=0).float()
        return self.motion(vectors)

    def forward(self, view: torch.Tensor, motion_features: torch.Tensor | None) -> torch.Tensor:
        """s_t from the view (B, F) and the motion's row of :meth:`motion_table` (B, hidden)."""
        view = (view - self.feat_mean) * self.feat_scale
        merged = self.view(self.view_dropout(view))
        if motion_features is not None:
            merged = merged + motion_features
        return self.merge(merged)


class Aggregator(nn.Module):
    """AGGREGATOR: the recurrent memory a_t of everything seen so far.

    ``rnn`` is the paper's cell a_t = ReLU(s_t + W a_{t-1}); ``lstm`` the option of the group's
    later code; ``none`` keeps no memory (a_t = s_t), which is what a single-view net is.
    """

    def __init__(self, hidden: int, cell: str):
        super().__init__()
        if cell not in CELLS:
            raise ValueError(f"cell must be one of {CELLS}, not {cell!r}")
        self.cell = cell
        self.hidden = hidden
        if cell == "rnn":
            self.recur = nn.Linear(hidden, hidden)
        elif cell == "lstm":
            self.lstm = nn.LSTMCell(hidden, hidden)

    def initial(self, batch: int, device: torch.device) -> tuple[torch.Tensor, ...]:
        """The state before the first view: zeros (a_0 = 0)."""
        zeros = torch.zeros((batch, self.hidden), device=device)
        return (zeros, zeros) if self.cell == "lstm" else (zeros,)

    def forward(self, s: torch.Tensor, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, tuple]:
        if self.cell == "rnn":
            a = torch.relu(s + self.recur(state[0]))
            return a, (a,)
        if self.cell == "lstm":
            h, c = self.lstm(s, state)
            return h, (h, c)
        return s, state


class Actor(nn.Module):
    """ACTOR: the policy pi(m | a_{t-1}, proprioception) over the discrete moves.

    Returns the log-probabilities of the distribution that is actually sampled from, masked to
    the allowed moves, so REINFORCE differentiates exactly what was sampled. ``softmax`` is the
    usual head; ``clamp`` is the paper figure's clamp-to-[0,1] then L1-normalise (a small floor
    keeps every allowed move possible so its log-probability stays finite).

    ``normalize`` puts a LayerNorm on a_{t-1} first. The ReLU recurrence lets |a_t| grow from
    step to step (look-ahead training makes it grow fastest), and a linear policy on a growing
    input gets sharper at every step until it is deterministic: the collapse seen on the
    built-in benchmark (docs/training.md). Normalising makes the policy's sharpness a learned
    quantity instead of a side effect of the aggregate's scale.
    """

    FLOOR = 1e-4

    def __init__(self, hidden: int, proprio_dim: int, n_moves: int, head: str, normalize: bool = False):
        super().__init__()
        if head not in ACTOR_HEADS:
            raise ValueError(f"actor head must be one of {ACTOR_HEADS}, not {head!r}")
        self.head = head
        self.norm = nn.LayerNorm(hidden) if normalize else nn.Identity()
        self.linear = nn.Linear(hidden + proprio_dim, n_moves)

    def forward(self, a: torch.Tensor, proprio: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        scores = self.linear(torch.cat([self.norm(a), proprio], dim=1))
        if self.head == "softmax":
            if mask is not None:
                scores = scores.masked_fill(~mask, float("-inf"))
            return torch.log_softmax(scores, dim=1)
        weights = scores.clamp(0.0, 1.0) + self.FLOOR
        if mask is not None:
            weights = weights * mask
        return torch.log(weights / weights.sum(dim=1, keepdim=True))


class ClassifierBank(nn.Module):
    """CLASSIFIER: one classifier per time step (separate weights), BatchNorm then Linear.

    A step beyond the trained horizon reuses the last classifier, so an agent trained for T
    steps can still be asked for a longer episode.
    """

    def __init__(self, hidden: int, n_classes: int, n_steps: int):
        super().__init__()
        self.heads = nn.ModuleList(
            nn.Sequential(nn.BatchNorm1d(hidden), nn.Linear(hidden, n_classes)) for _ in range(n_steps)
        )

    def forward(self, aggregates: torch.Tensor) -> torch.Tensor:
        """Class scores (logits) after every step, (B, T, C), from aggregates (B, T, H)."""
        last = len(self.heads) - 1
        return torch.stack(
            [self.heads[min(t, last)](aggregates[:, t]) for t in range(aggregates.shape[1])], dim=1
        )


class Lookahead(nn.Module):
    """LOOKAHEAD: forecast the next aggregate from the current one and the chosen motion."""

    def __init__(self, hidden: int, proprio_dim: int, width: int = 100):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(hidden + 2 + proprio_dim, width), nn.ReLU(), nn.Linear(width, hidden)
        )

    def forward(self, a: torch.Tensor, motion: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([a, motion, proprio], dim=-1))
