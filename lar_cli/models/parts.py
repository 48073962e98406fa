"""The five modules of the active recognition network (names and sizes as in the paper).

Each module is small and knows nothing about episodes; :mod:`lar_cli.models.recognizer` wires
them into a batched rollout. Sizes default to the paper's SUN360 architecture figure.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

CELLS = ("rnn", "lstm", "none")
ACTOR_HEADS = ("softmax", "clamp")


class Dense(nn.Module):
    """A fully connected layer like ``nn.Linear``, but with its weight stored (in, out).

    The per-step layers of a rollout multiply a small batch (B = 32) by the weight; on CPU the
    matmul with a row-major (in, out) weight is 1.4-1.7x faster than nn.Linear's transposed
    (out, in) one (benchmarks/README_train.md). Initialised as nn.Linear.
    """

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        bound = in_features**-0.5
        self.weight = nn.Parameter(torch.empty(in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))

    @property
    def in_features(self) -> int:
        return self.weight.shape[0]

    @property
    def out_features(self) -> int:
        return self.weight.shape[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            return torch.addmm(self.bias, x, self.weight)
        return torch.addmm(self.bias, x.reshape(-1, x.shape[-1]), self.weight).view(*x.shape[:-1], -1)


def per_step_batch_norm(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    running_mean: torch.Tensor,
    running_var: torch.Tensor,
    training: bool,
    momentum: float = 0.1,
    eps: float = 1e-5,
) -> torch.Tensor:
    """BatchNorm of x (B, T, H) over the batch, separately for every step t, in one op.

    Seen as B rows of T*H channels, each step's features are their own channels, so one
    ``F.batch_norm`` call normalises every step with its own batch statistics, as T calls of a
    BatchNorm1d on x[:, t] would. Parameters and statistics are either (T, H), one set per step
    (updated in place: pass views), or (H,), shared by all steps; shared running statistics
    then end where T successive BatchNorm1d calls on steps 1..T would leave them.
    """
    batch, steps, hidden = x.shape
    shared = running_mean.dim() == 1
    if shared:
        weight, bias = weight.repeat(steps), bias.repeat(steps)
        mean, var = running_mean.repeat(steps), running_var.repeat(steps)
    else:
        weight, bias = weight.reshape(-1), bias.reshape(-1)
        mean, var = running_mean.reshape(-1), running_var.reshape(-1)
    out = F.batch_norm(x.reshape(batch, steps * hidden), mean, var, weight, bias, training, momentum, eps)
    if shared and training:  # mean[t] = (1-m) r + m stat_t; apply the T updates in order
        keep = 1.0 - momentum
        weights = keep ** torch.arange(steps - 1, -1, -1, dtype=x.dtype, device=x.device)[:, None]
        for stat, updated in ((running_mean, mean), (running_var, var)):
            per_step = updated.view(steps, hidden) - keep * stat  # m * stat_t
            stat.mul_(keep**steps).add_((weights * per_step).sum(dim=0))
    return out.view(batch, steps, hidden)


class _KnownProjection(torch.autograd.Function):
    """``x @ weight + bias`` (a :class:`Dense` layer) whose value is already known: only its gradient is computed.

    A rollout projects each view while it chooses moves; replaying the episode for gradients
    reuses those projections instead of repeating the widest matmul of the network, and
    computes the weight's gradient over all B x T views in one matmul. ``x`` never needs a
    gradient (views are data).
    """

    @staticmethod
    def forward(ctx, value, x, weight, bias):
        ctx.save_for_backward(x)
        return value.view_as(value)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        flat_grad, flat_x = grad.reshape(-1, grad.shape[-1]), x.reshape(-1, x.shape[-1])
        return None, None, flat_x.t() @ flat_grad, flat_grad.sum(dim=0)


def dropout_mask(shape: tuple[int, ...], p: float, device: torch.device) -> torch.Tensor | None:
    """An inverted-dropout mask (0 or 1/(1-p)) drawn from torch's global generator; None if p=0."""
    if not p:
        return None
    return torch.empty(shape, device=device).bernoulli_(1.0 - p) / (1.0 - p)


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

    A sensor is used twice per training episode (see ``ActiveRecognizer.rollout``): step by
    step without gradients while moves are chosen (:meth:`step`), then on all T views at
    once with gradients (:meth:`replay`). Both normalise each step with its own batch
    statistics and use the same dropout masks, so both compute the same s_t.
    """

    def __init__(self, feature_dim: int, hidden: int, motion_dim: int, dropout: float, view_dropout: float):
        super().__init__()
        self.register_buffer("feat_mean", torch.zeros(feature_dim))
        self.register_buffer("feat_scale", torch.ones(feature_dim))
        self.view_dropout, self.dropout = view_dropout, dropout
        self.view = Dense(feature_dim, hidden)
        if motion_dim:
            self.motion = nn.Sequential(nn.Linear(2, motion_dim), nn.ReLU(), nn.Linear(motion_dim, hidden, bias=False))
        else:
            self.motion = None
        self.fuse = Dense(hidden, hidden)
        self.norm = nn.BatchNorm1d(hidden)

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

    def dropout_masks(self, batch: int, steps: int, device: torch.device) -> tuple[torch.Tensor | None, ...]:
        """Dropout masks for a whole episode, (B, T, F) on views and (B, T, H) after the merge."""
        if not self.training:
            return None, None
        return (
            dropout_mask((batch, steps, self.view.in_features), self.view_dropout, device),
            dropout_mask((batch, steps, self.fuse.out_features), self.dropout, device),
        )

    def prepare(self, views: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Standardised (and dropped-out) views: the input of the view projection."""
        views = (views - self.feat_mean) * self.feat_scale
        return views if mask is None else views * mask

    def _merge(self, projected: torch.Tensor, motion_rows: torch.Tensor | None) -> torch.Tensor:
        """The fused pre-normalisation vector from the projected view and the motion's row."""
        merged = projected if motion_rows is None else projected + motion_rows
        return self.fuse(torch.relu(merged))

    def step(
        self,
        views: torch.Tensor,
        motion_rows: torch.Tensor | None,
        masks: tuple[torch.Tensor | None, torch.Tensor | None],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """s_t of one step (B, H), plus the prepared views and their projection for :meth:`replay`.

        In training mode the batch's own statistics normalise, as in :meth:`replay`, but the
        running statistics are left for the replay to update once.
        """
        prepared = self.prepare(views, masks[0])
        projected = self.view(prepared)
        pre = self._merge(projected, motion_rows)
        if self.training:
            s = F.batch_norm(pre, None, None, self.norm.weight, self.norm.bias, True, 0.0, self.norm.eps)
        else:
            s = self.norm(pre)
        return (s if masks[1] is None else s * masks[1]), prepared, projected

    def replay(
        self,
        prepared: torch.Tensor,
        projected: torch.Tensor | None,
        motion_rows: torch.Tensor | None,
        merge_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """s_1..s_T (B, T, H) of all steps at once, from the prepared views (B, T, F).

        ``projected``: their projections as :meth:`step` computed them (only the gradient is
        then new); None projects them here.
        """
        if projected is None:
            projected = self.view(prepared)
        else:
            projected = _KnownProjection.apply(projected, prepared, self.view.weight, self.view.bias)
        pre = self._merge(projected, motion_rows)
        norm = self.norm
        s = per_step_batch_norm(
            pre, norm.weight, norm.bias, norm.running_mean, norm.running_var, self.training, norm.momentum, norm.eps
        )  # fmt: skip
        return s if merge_mask is None else s * merge_mask


class _ReluRecurrence(torch.autograd.Function):
    """a_t = ReLU(s_t + a_{t-1} W + b), a_0 = 0 (W stored (in, out) as in :class:`Dense`),
    over all T steps, with a hand-written BPTT.

    As one autograd node instead of 3T: the weight gradient is one matmul over B x (T-1)
    steps and only the (B, H) x (H, H) product per step stays sequential. Internally
    time-major, so every per-step slice is contiguous. Checked against autograd's own
    gradient in tests/test_models.py.
    """

    @staticmethod
    def forward(ctx, s, weight, bias):
        steps = [torch.relu(s[:, 0] + bias)]
        for t in range(1, s.shape[1]):
            steps.append(torch.relu(torch.addmm(s[:, t] + bias, steps[-1], weight)))
        ctx.save_for_backward(torch.stack(steps), weight)  # (T, B, H)
        return torch.stack(steps, dim=1)

    @staticmethod
    def backward(ctx, grad):
        out, weight = ctx.saved_tensors
        grad, relu_backward = grad.transpose(0, 1), torch.ops.aten.threshold_backward
        per_step = [relu_backward(grad[-1], out[-1], 0)]
        for t in range(out.shape[0] - 2, -1, -1):
            per_step.append(relu_backward(torch.addmm(grad[t], per_step[-1], weight.t()), out[t], 0))
        grad_pre = torch.stack(per_step[::-1])  # (T, B, H): the gradient at each pre-activation
        hidden = out.shape[-1]
        grad_weight = out[:-1].reshape(-1, hidden).t() @ grad_pre[1:].reshape(-1, hidden)
        return grad_pre.transpose(0, 1), grad_weight, grad_pre.sum(dim=(0, 1))


class Aggregator(nn.Module):
    """AGGREGATOR: the recurrent memory a_t of everything seen so far.

    ``rnn`` is the paper's cell a_t = ReLU(s_t + W a_{t-1}); ``lstm`` the option of the group's
    later code; ``none`` keeps no memory (a_t = s_t), which is what a single-view net is.
    :meth:`forward` takes one step; :meth:`replay` runs all steps of known s_t with gradients.
    """

    def __init__(self, hidden: int, cell: str):
        super().__init__()
        if cell not in CELLS:
            raise ValueError(f"cell must be one of {CELLS}, not {cell!r}")
        self.cell = cell
        self.hidden = hidden
        if cell == "rnn":
            self.recur = Dense(hidden, hidden)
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

    def replay(self, s: torch.Tensor) -> torch.Tensor:
        """a_1..a_T (B, T, H) from s_1..s_T (B, T, H)."""
        if self.cell == "rnn":
            return _ReluRecurrence.apply(s, self.recur.weight, self.recur.bias)
        if self.cell == "none":
            return s
        state, out = self.initial(s.shape[0], s.device), []
        for t in range(s.shape[1]):
            a, state = self(s[:, t], state)
            out.append(a)
        return torch.stack(out, dim=1)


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

    The T heads are stored stacked, (T, H) BatchNorm parameters and statistics and (T, H, C)
    weights, so every step is classified in one batch-norm and one batched matmul instead of
    2T small modules: a training step is bound by the number of ops, not by their FLOPs. Each
    step still normalises with its own batch statistics, exactly as T separate BatchNorm1d.

    A step beyond the trained horizon reuses the last classifier, so an agent trained for T
    steps can still be asked for a longer episode. A bank of one classifier (the single-view
    net) can also be trained on T views: they are then one batch of B*T views.
    """

    MOMENTUM, EPS = 0.1, 1e-5  # BatchNorm1d's defaults

    def __init__(self, hidden: int, n_classes: int, n_steps: int):
        super().__init__()
        self.n_steps = n_steps
        self.norm_weight = nn.Parameter(torch.ones(n_steps, hidden))
        self.norm_bias = nn.Parameter(torch.zeros(n_steps, hidden))
        self.register_buffer("running_mean", torch.zeros(n_steps, hidden))
        self.register_buffer("running_var", torch.ones(n_steps, hidden))
        bound = hidden**-0.5  # nn.Linear's initialisation
        self.weight = nn.Parameter(torch.empty(n_steps, hidden, n_classes).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_steps, n_classes).uniform_(-bound, bound))

    def forward(self, aggregates: torch.Tensor) -> torch.Tensor:
        """Class scores (logits) after every step, (B, T, C), from aggregates (B, T, H)."""
        batch, steps, hidden = aggregates.shape
        if steps > self.n_steps and self.training:
            if self.n_steps != 1:
                raise ValueError(f"a bank of {self.n_steps} classifiers cannot be trained on {steps} steps")
            return self(aggregates.reshape(batch * steps, 1, hidden)).reshape(batch, steps, -1)
        if steps <= self.n_steps:  # slices are views: training updates the statistics in place
            pick = slice(0, steps)
        else:
            pick = torch.arange(steps, device=aggregates.device).clamp(max=self.n_steps - 1)
        normed = per_step_batch_norm(
            aggregates, self.norm_weight[pick], self.norm_bias[pick], self.running_mean[pick],
            self.running_var[pick], self.training, self.MOMENTUM, self.EPS,
        )  # fmt: skip
        return torch.baddbmm(self.bias[pick][:, None], normed.transpose(0, 1), self.weight[pick]).transpose(0, 1)


class Lookahead(nn.Module):
    """LOOKAHEAD: forecast the next aggregate from the current one and the chosen motion."""

    def __init__(self, hidden: int, proprio_dim: int, width: int = 100):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(hidden + 2 + proprio_dim, width), nn.ReLU(), nn.Linear(width, hidden)
        )

    def forward(self, a: torch.Tensor, motion: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([a, motion, proprio], dim=-1))
