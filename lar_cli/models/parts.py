"""The five modules of the active recognition network (names and sizes as in the paper).

Each module is small and knows nothing about episodes; :mod:`lar_cli.models.recognizer` wires
them into a batched rollout. Sizes default to the paper's SUN360 architecture figure.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Categorical

CELLS = ("rnn", "lstm", "none")
ACTOR_HEADS = ("softmax", "clamp")


class StepBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d of one step's (B, H) or of a whole episode's (B, T, H), each step over its batch.

    The sensor is run step by step while exploring and on all B x T views at once when the
    explored episode is replayed with gradients; both must compute what a BatchNorm1d called
    at every step computes. In training mode each step t is normalised with the statistics of
    x[:, t] over the batch: seen as B rows of T*H channels, one ``F.batch_norm`` does all T
    steps (one autograd node instead of T). The running statistics end where successive
    BatchNorm1d calls on the steps leave them; ``counted``: how many leading steps the explore
    pass already counted that way. Eval mode uses the running statistics for every step.
    ``num_batches_tracked`` is not counted: with a fixed momentum BatchNorm1d never reads it,
    and a step of the rollout is bound by its number of small ops.
    """

    def forward(self, x: torch.Tensor, counted: int = 0) -> torch.Tensor:
        if x.dim() == 2:  # one step: BatchNorm1d
            track = counted == 0 or not self.training
            running = (self.running_mean, self.running_var) if track else (None, None)
            return F.batch_norm(x, *running, self.weight, self.bias, self.training, self.momentum, self.eps)
        batch, steps, hidden = x.shape
        if not self.training:
            flat = x.reshape(batch * steps, hidden)
            out = F.batch_norm(flat, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
            return out.view_as(x)
        self._update_running_statistics(x.detach()[:, counted:])
        out = F.batch_norm(
            x.reshape(batch, steps * hidden),
            None,
            None,
            self.weight.repeat(steps),
            self.bias.repeat(steps),
            True,
            0.0,
            self.eps,
        )
        return out.view_as(x)

    @torch.no_grad()
    def _update_running_statistics(self, steps: torch.Tensor) -> None:
        """What BatchNorm1d does to its running statistics on x[:, 1], ..., x[:, T], in that order."""
        for t in range(steps.shape[1]):
            F.batch_norm(steps[:, t], self.running_mean, self.running_var, None, None, True, self.momentum, self.eps)


def dropout_mask(shape: tuple[int, ...], p: float, device: torch.device) -> torch.Tensor | None:
    """An inverted-dropout mask (0 or 1/(1-p)) drawn from torch's global generator; None if p=0."""
    if not p:
        return None
    return torch.empty(shape, device=device).bernoulli_(1.0 - p) / (1.0 - p)


class Sensor(nn.Module):
    """SENSOR: fuse the view's features with the motion that led to it into one vector s_t.

    s_t = Dropout(BN(Linear_f(ReLU(Linear_v(x_t) + Linear_m(motion_t))))), for one step's
    views (B, F) or every step's (B, T, F) at once (:class:`StepBatchNorm` normalises each step
    over its own batch either way).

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
        self.view_dropout, self.dropout = view_dropout, dropout
        self.view = nn.Linear(feature_dim, hidden)
        if motion_dim:
            self.motion = nn.Sequential(nn.Linear(2, motion_dim), nn.ReLU(), nn.Linear(motion_dim, hidden, bias=False))
        else:
            self.motion = None
        self.fuse = nn.Linear(hidden, hidden)
        self.norm = StepBatchNorm(hidden)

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


        ``out``: where to write them (exploring writes each step's into one (B, T, F) tensor,
        which the replay then reads).
        """
        prepared = torch.sub(views, self.feat_mean, out=out).mul_(self.feat_scale)
        return prepared if mask is None else prepared.mul_(mask)

    def forward(
        self,
        prepared: torch.Tensor,
        motion_rows: torch.Tensor | None,
        merge_mask: torch.Tensor | None,
        counted: int = 0,
    ) -> torch.Tensor:
        """s for prepared views (see :meth:`prepare`), one step's (B, F) or every step's (B, T, F).

        ``counted``: see :class:`StepBatchNorm`.
        """
        merged = self.view(prepared)
        if motion_rows is not None:
            merged = merged + motion_rows
        s = self.norm(self.fuse(torch.relu(merged)), counted)
        return s if merge_mask is None else s * merge_mask


class Aggregator(nn.Module):
    """AGGREGATOR: the recurrent memory a_t of everything seen so far.

    ``rnn`` is the paper's cell a_t = ReLU(s_t + W a_{t-1}); ``lstm`` the option of the group's
    later code; ``none`` keeps no memory (a_t = s_t), which is what a single-view net is.
    :meth:`forward` takes one step; :meth:`sequence` runs it over all T steps.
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

    def branch(self, s: torch.Tensor, state: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """a (N, K, H): :meth:`forward` from each of N states into each of its K inputs s (N, K, H).

        The ReLU cell's W a_{t-1} is the same for the K branches of a state, so it is computed
        once per state; the LSTM cell mixes input and state inside, so its state is repeated.
        """
        k = s.shape[1]
        if self.cell == "rnn":
            return torch.relu(s + self.recur(state[0])[:, None, :])
        if self.cell == "lstm":
            h, _ = self.lstm(s.flatten(0, 1), tuple(part.repeat_interleave(k, dim=0) for part in state))
            return h.view_as(s)
        return s

    def sequence(self, s: torch.Tensor) -> torch.Tensor:
        """a_1..a_T (B, T, H) from s_1..s_T (B, T, H), one step after the other from a_0 = 0.

        The ReLU cell is :meth:`forward`'s a_t = ReLU(s_t + W a_{t-1} + b) in fewer autograd
        nodes: the bias is added to every step at once, a_1 = ReLU(s_1 + b) skips the product
        with a_0 = 0, and ``unbind`` splits the steps in one node (indexing s[:, t] would be T,
        each with a (B, T, H) gradient of its own).
        """
        if self.cell == "none":
            return s
        if self.cell == "rnn":
            steps = (s + self.recur.bias).unbind(dim=1)
            out = [torch.relu(steps[0])]
            for shifted in steps[1:]:
                out.append(torch.relu(torch.addmm(shifted, out[-1], self.recur.weight.t())))
            return torch.stack(out, dim=1)
        state, out = self.initial(s.shape[0], s.device), []
        for step in s.unbind(dim=1):
            a, state = self(step, state)
            out.append(a)
        return torch.stack(out, dim=1)


class Actor(nn.Module):
    """ACTOR: the policy pi(m | a_{t-1}, proprioception) over the discrete moves.

    Returns the distribution that is actually sampled from (a ``Categorical``), masked to the
    allowed moves, so REINFORCE differentiates exactly what was sampled. ``softmax`` is the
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

    def forward(self, a: torch.Tensor, proprio: torch.Tensor, mask: torch.Tensor | None) -> Categorical:
        # No argument validation: the logits are this layer's output, the moves were drawn from
        # them, and checking both took a third of the policy's share of a step (README_train.md).
        return Categorical(logits=self.unnormalised(a, proprio, mask), validate_args=False)

    def unnormalised(self, a: torch.Tensor, proprio: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The log-probabilities up to a constant per row: all that sampling or an arg-max needs."""
        scores = self.linear(torch.cat([self.norm(a), proprio], dim=-1))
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

    def forward(self, aggregates: torch.Tensor, first_step: int = 0) -> torch.Tensor:
        """Class scores (logits) after every step, (B, T, C), from aggregates (B, T, H).

        ``first_step``: the aggregates are those of steps first_step+1.., not 1.. (evaluation
        only: a search that scores just the last step of many episodes classifies just that).
        """
        batch, steps, hidden = aggregates.shape
        if steps > self.n_steps and self.training:
            if self.n_steps != 1:
                raise ValueError(f"a bank of {self.n_steps} classifiers cannot be trained on {steps} steps")
            return self(aggregates.reshape(batch * steps, 1, hidden)).reshape(batch, steps, -1)
        if first_step and self.training:
            raise ValueError("only a bank in evaluation mode classifies from a later first step")
        heads = (self.norm_weight, self.norm_bias, self.running_mean, self.running_var, self.weight, self.bias)
        if first_step == 0 and steps < self.n_steps:  # slices are views: training updates the statistics in place
            heads = tuple(h[:steps] for h in heads)
        elif first_step or steps > self.n_steps:
            pick = torch.arange(first_step, first_step + steps, device=aggregates.device).clamp(max=self.n_steps - 1)
            heads = tuple(h[pick] for h in heads)
        norm_weight, norm_bias, mean, var, weight, bias = heads
        normed = F.batch_norm(  # each step's features are their own channels (see StepBatchNorm)
            aggregates.reshape(batch, steps * hidden),
            mean.reshape(-1),
            var.reshape(-1),
            norm_weight.reshape(-1),
            norm_bias.reshape(-1),
            self.training,
            self.MOMENTUM,
            self.EPS,
        ).view(batch, steps, hidden)
        return torch.baddbmm(bias[:, None], normed.transpose(0, 1), weight).transpose(0, 1)


class Decoder(nn.Module):
    """DECODER (look-around): the whole view grid from what has been seen, every view's target.

    x^_t = W_2 ReLU(W_1 [a_t, p_t]) reshaped to (V, D): all V views of the grid in the episode's
    own frame (Jayaraman & Grauman, CVPR 2018: azimuths counted from the first view's, where the
    agent cannot know its azimuth), each a D-vector of the view's target (lar_cli.training.
    completion). p_t is the known pose coordinate (the elevation on a panorama): with the
    motions the aggregate has seen, it places the episode's views on the grid's known axis.

    ``target`` says what a view's target is. "features": its feature vector standardised with
    the training views' mean and spread, projected onto their main directions and scaled; that
    recipe is kept as buffers, saved with the weights, so that a run computes the very targets it
    was trained for on any split. "pixels": its thumbnail (h, w, C) uint8 as D = h * w * C
    numbers in [0, 1], a fixed recipe with no buffer.
    """

    TARGETS = ("features", "pixels")

    def __init__(
        self,
        hidden: int,
        proprio_dim: int,
        n_views: int,
        view_dim: int,
        feature_dim: int,
        width: int = 512,
        target: str = "features",
    ):
        super().__init__()
        if target not in self.TARGETS:
            raise ValueError(f"target must be one of {self.TARGETS}, not {target!r}")
        self.n_views, self.view_dim, self.target = n_views, view_dim, target
        self.net = nn.Sequential(
            nn.Linear(hidden + proprio_dim, width), nn.ReLU(), nn.Linear(width, n_views * view_dim)
        )
        if target == "features":
            self.register_buffer("target_mean", torch.zeros(feature_dim))
            self.register_buffer("target_scale", torch.ones(feature_dim))
            self.register_buffer("target_basis", torch.eye(feature_dim, view_dim))
            self.register_buffer("target_norm", torch.ones(()))

    def forward(self, a: torch.Tensor, proprio: torch.Tensor, views: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, V, D) completions from aggregates (B, T, H) and proprioception (B, T, P); with
        ``views`` (K indices of the frame), only those views', (B, T, K, D): the rows of W_2 that
        predict them, so a training batch can decode a sample of the grid at K / V of the cost."""
        if views is None:
            out = self.net(torch.cat([a, proprio], dim=-1))
            return out.view(*a.shape[:-1], self.n_views, self.view_dim)
        hidden = self.net[1](self.net[0](torch.cat([a, proprio], dim=-1)))
        last = self.net[2]
        weight = last.weight.view(self.n_views, self.view_dim, -1)[views].flatten(0, 1)
        out = F.linear(hidden, weight, last.bias.view(self.n_views, -1)[views].flatten())
        return out.view(*a.shape[:-1], len(views), self.view_dim)

    def targets(self, views: torch.Tensor) -> torch.Tensor:
        """The targets (..., D) of views: feature vectors (..., F) standardised, projected and
        scaled; or, for pixels, thumbnails (..., h, w, C) uint8 flattened and divided by 255."""
        if self.target == "pixels":
            flat = views.flatten(-3)
            if flat.shape[-1] != self.view_dim:
                raise ValueError(f"thumbnails of {flat.shape[-1]} numbers for a decoder of {self.view_dim}")
            return flat.float() / 255.0
        standard = (views.float() - self.target_mean) * self.target_scale
        return standard @ self.target_basis * self.target_norm


class Critic(nn.Module):
    """CRITIC (look-around): V(a_t, p_t), the error a policy is expected to remove from choice
    t + 1 to the end of the episode, learned by regression on what it did remove; the actor's
    REINFORCE advantage is the removal less this value (the papers' critic baseline), which,
    unlike the batch's mean, can tell a start from which much can be learned from one from
    which little can."""

    def __init__(self, hidden: int, proprio_dim: int, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden + proprio_dim, width), nn.ReLU(), nn.Linear(width, 1))

    def forward(self, a: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(B, K) values from aggregates (B, K, H) and proprioception (B, K, P)."""
        return self.net(torch.cat([a, proprio], dim=-1)).squeeze(-1)


class Lookahead(nn.Module):
    """LOOKAHEAD: forecast the next aggregate from the current one and the chosen motion."""

    def __init__(self, hidden: int, proprio_dim: int, width: int = 100):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden + 2 + proprio_dim, width), nn.ReLU(), nn.Linear(width, hidden))

    def forward(self, a: torch.Tensor, motion: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([a, motion, proprio], dim=-1))
