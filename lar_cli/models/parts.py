"""The five modules of the active recognition network (names and sizes as in the paper).

Each module is small and knows nothing about episodes; :mod:`lar_cli.models.recognizer` wires
them into a batched rollout. Sizes default to the paper's SUN360 architecture figure.
"""

from __future__ import annotations

from typing import NamedTuple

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


class SensorTape(NamedTuple):
    """What exploring keeps of the sensor's forward pass for its hand-written backward, (B, T, .) each."""

    prepared: torch.Tensor  # the standardised (dropped-out) views: the view projection's input
    hidden: torch.Tensor  # ReLU(projected view + motion row): the fuse layer's input
    pre: torch.Tensor  # the fuse layer's output: the batch-norm's input
    mask: torch.Tensor | None  # the dropout mask after the batch-norm

    @classmethod
    def over_time(cls, prepared: torch.Tensor, steps: "list[SensorTape]", mask: torch.Tensor | None) -> "SensorTape":
        """One tape (B, T, .) from T steps' tapes (B, .), whose prepared views are already in ``prepared``."""
        hidden = torch.stack([step.hidden for step in steps], dim=1)
        pre = torch.stack([step.pre for step in steps], dim=1)
        return cls(prepared, hidden, pre, mask)


class _KnownSensor(torch.autograd.Function):
    """The sensor's s_1..s_T, already computed while exploring: only the gradient is new.

    s_t = BN_t(ReLU(x_t W_v + b_v + r_t) W_f + b_f) * mask_t, with BN_t the batch-norm over
    the batch at step t and r_t the motion's row. Written out by hand, the backward pass is
    a dozen ops over all B x T views at once, where replaying the forward pass with autograd
    took three times as many, and it skips recomputing the forward pass altogether. ``x``
    never needs a gradient (views are data). Checked against autograd in tests/test_models.py.
    """

    @staticmethod
    def forward(ctx, s, motion_rows, view_w, view_b, fuse_w, fuse_b, norm_w, norm_b, norm, tape, training):
        running = (None, None) if training else (norm.running_mean, norm.running_var)  # training updates them
        ctx.save_for_backward(tape.prepared, tape.hidden, tape.pre, tape.mask, fuse_w, norm_w, *running)
        ctx.eps, ctx.training = norm.eps, training
        return s.view_as(s)

    @staticmethod
    def backward(ctx, grad):
        prepared, hidden, pre, mask, fuse_w, norm_w, running_mean, running_var = ctx.saved_tensors
        batch, steps, width = pre.shape
        if mask is not None:
            grad = grad * mask
        flat_pre = pre.reshape(batch, steps * width)  # each step's features are its own channels
        if ctx.training:  # each step was normalised with its own batch statistics
            _, mean, invstd = torch.native_batch_norm(flat_pre, None, None, None, None, True, 0.0, ctx.eps)
            statistics = (None, None, mean, invstd)  # (torch.var_mean is 15x slower here)
        else:  # with the running statistics, the same for every step
            statistics = (running_mean.repeat(steps), running_var.repeat(steps), None, None)
        grad_pre, grad_norm_w, grad_norm_b = torch.ops.aten.native_batch_norm_backward(
            grad.reshape(batch, steps * width), flat_pre, norm_w.repeat(steps), *statistics,
            ctx.training, ctx.eps, [True, True, True],
        )  # fmt: skip
        grad_pre = grad_pre.view(batch * steps, width)
        hidden = hidden.reshape(batch * steps, width)
        grad_fuse_w, grad_fuse_b = hidden.t() @ grad_pre, grad_pre.sum(dim=0)
        grad_merged = torch.ops.aten.threshold_backward(grad_pre @ fuse_w.t(), hidden, 0)
        grad_view_w = prepared.reshape(batch * steps, -1).t() @ grad_merged
        grad_rows = grad_merged.view(batch, steps, width) if ctx.needs_input_grad[1] else None
        per_step = (grad_norm_w.view(steps, width).sum(dim=0), grad_norm_b.view(steps, width).sum(dim=0))
        grads = (grad_rows, grad_view_w, grad_merged.sum(dim=0), grad_fuse_w, grad_fuse_b, *per_step)
        return (None, *grads, None, None, None)  # nothing for s, norm, tape, training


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

    A training episode runs the sensor once, without gradients, step by step while moves are
    chosen (:meth:`step`) or on all T views at once (:meth:`forward_views`); both keep a
    :class:`SensorTape`, from which :meth:`differentiable` computes the gradient by hand.
    Each step is normalised with its own batch statistics, and the running statistics end
    where T successive BatchNorm1d calls would leave them.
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

    def prepare(self, views: torch.Tensor, mask: torch.Tensor | None, out: torch.Tensor | None = None) -> torch.Tensor:
        """Standardised (and dropped-out) float32 views of any float dtype: the view projection's input.

        ``out``: where to write them (a rollout writes each step's into one (B, T, F) tensor).
        """
        prepared = torch.sub(views, self.feat_mean, out=out).mul_(self.feat_scale)
        return prepared if mask is None else prepared.mul_(mask)

    def _normalise(self, pre: torch.Tensor) -> torch.Tensor:
        """The batch-norm of one step's (B, H) or every step's (B, T, H) fused vectors."""
        norm = self.norm
        if pre.dim() == 3:
            return per_step_batch_norm(
                pre, norm.weight, norm.bias, norm.running_mean, norm.running_var, self.training, norm.momentum, norm.eps
            )  # fmt: skip
        return F.batch_norm(
            pre, norm.running_mean, norm.running_var, norm.weight, norm.bias, self.training, norm.momentum, norm.eps
        )  # fmt: skip

    def forward_views(
        self, prepared: torch.Tensor, motion_rows: torch.Tensor | None, merge_mask: torch.Tensor | None
    ) -> tuple[torch.Tensor, SensorTape]:
        """s for prepared views, one step's (B, F) or every step's (B, T, F), and its tape."""
        merged = self.view(prepared)
        if motion_rows is not None:
            merged = merged + motion_rows
        hidden = torch.relu(merged)
        pre = self.fuse(hidden)
        s = self._normalise(pre)
        return (s if merge_mask is None else s * merge_mask), SensorTape(prepared, hidden, pre, merge_mask)

    def step(
        self,
        views: torch.Tensor,
        motion_rows: torch.Tensor | None,
        masks: tuple[torch.Tensor | None, torch.Tensor | None],
        prepared: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, SensorTape]:
        """s_t of one step (B, H) from the raw views, and the step's tape (``prepared``: see :meth:`prepare`)."""
        return self.forward_views(self.prepare(views, masks[0], prepared), motion_rows, masks[1])

    def differentiable(self, s: torch.Tensor, motion_rows: torch.Tensor | None, tape: SensorTape) -> torch.Tensor:
        """s_1..s_T (B, T, H) as computed without gradients, now attached to the sensor's weights."""
        view, fuse, norm = self.view, self.fuse, self.norm
        return _KnownSensor.apply(
            s, motion_rows, view.weight, view.bias, fuse.weight, fuse.bias, norm.weight, norm.bias, norm, tape,
            self.training,
        )  # fmt: skip


class _ReluRecurrence(torch.autograd.Function):
    """a_t = ReLU(s_t + a_{t-1} W + b), a_0 = 0 (W stored (in, out) as in :class:`Dense`),
    over all T steps, with a hand-written BPTT.

    As one autograd node instead of 3T: the weight gradient is one matmul over B x (T-1)
    steps and only the (B, H) x (H, H) product per step stays sequential. ``known``: the
    a_t an exploring pass already computed from these s_t, which are then not recomputed.
    Checked against autograd's own gradient in tests/test_models.py.
    """

    @staticmethod
    def forward(ctx, s, weight, bias, known=None):
        if known is None:
            steps = [torch.relu(s[:, 0] + bias)]
            for t in range(1, s.shape[1]):
                steps.append(torch.relu(torch.addmm(s[:, t] + bias, steps[-1], weight)))
            known = torch.stack(steps, dim=1)
        ctx.save_for_backward(known, weight)
        return known.view_as(known)

    @staticmethod
    def backward(ctx, grad):
        out, weight = ctx.saved_tensors  # (B, T, H)
        relu_backward, back = torch.ops.aten.threshold_backward, weight.t()
        per_step = [relu_backward(grad[:, -1], out[:, -1], 0)]
        for t in range(out.shape[1] - 2, -1, -1):
            per_step.append(relu_backward(torch.addmm(grad[:, t], per_step[-1], back), out[:, t], 0))
        grad_pre = torch.stack(per_step[::-1], dim=1)  # (B, T, H): the gradient at each pre-activation
        hidden = out.shape[-1]
        grad_weight = out[:, :-1].reshape(-1, hidden).t() @ grad_pre[:, 1:].reshape(-1, hidden)
        return grad_pre, grad_weight, grad_pre.sum(dim=(0, 1)), None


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

    def replay(self, s: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        """a_1..a_T (B, T, H) from s_1..s_T (B, T, H), with gradients.

        ``known``: the a_t that a pass without gradients computed from the same s_t; the ReLU
        cell then only attaches them to the graph, the LSTM cell recomputes them anyway.
        """
        if self.cell == "rnn":
            return _ReluRecurrence.apply(s, self.recur.weight, self.recur.bias, known)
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
        return torch.log_softmax(self.unnormalised(a, proprio, mask), dim=1)

    def unnormalised(self, a: torch.Tensor, proprio: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The log-probabilities up to a constant per row: all that sampling or an arg-max needs."""
        scores = self.linear(torch.cat([self.norm(a), proprio], dim=1))
        if self.head == "softmax":
            return scores if mask is None else scores.masked_fill(~mask, float("-inf"))
        weights = scores.clamp(0.0, 1.0) + self.FLOOR
        return (weights if mask is None else weights * mask).log()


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
        heads = (self.norm_weight, self.norm_bias, self.running_mean, self.running_var, self.weight, self.bias)
        if steps < self.n_steps:  # slices are views: training updates the statistics in place
            heads = tuple(h[:steps] for h in heads)
        elif steps > self.n_steps:
            pick = torch.arange(steps, device=aggregates.device).clamp(max=self.n_steps - 1)
            heads = tuple(h[pick] for h in heads)
        norm_weight, norm_bias, mean, var, weight, bias = heads
        normed = per_step_batch_norm(
            aggregates, norm_weight, norm_bias, mean, var, self.training, self.MOMENTUM, self.EPS
        )  # fmt: skip
        return torch.baddbmm(bias[:, None], normed.transpose(0, 1), weight).transpose(0, 1)


class Lookahead(nn.Module):
    """LOOKAHEAD: forecast the next aggregate from the current one and the chosen motion."""

    def __init__(self, hidden: int, proprio_dim: int, width: int = 100):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(hidden + 2 + proprio_dim, width), nn.ReLU(), nn.Linear(width, hidden)
        )

    def forward(self, a: torch.Tensor, motion: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([a, motion, proprio], dim=-1))
