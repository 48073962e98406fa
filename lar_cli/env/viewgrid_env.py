"""Batched episodes on an in-memory view grid.

An episode is an instance (which scene or video) and a pose (elevation index, azimuth index).
Every operation here takes a whole batch of episodes as tensors, so a training step never loops
over episodes in Python. Features stay float16 in memory (the grid of a SUN360-scale split is
gigabytes); only the gathered views of a batch are converted to float32.

A pose can also be named by its *cell*, ``elevation * n_azim + azimuth``. Moves, proprioception
and the allowed-move masks are tabulated per cell when the environment is made, so the per-step
methods, which all take cells (``*_cells``), are one or two table lookups: a rollout's step is
bound by the number of small ops. ``cell`` and ``pose`` convert between the two names.
"""

from __future__ import annotations

import numpy as np
import torch

from lar_cli.core.errors import LarError
from lar_cli.data.viewgrid import SplitData, ViewGridMeta


class ViewGridEnv:
    """Moves, observations and proprioception for batches of episodes on one split."""

    def __init__(
        self,
        split: SplitData,
        meta: ViewGridMeta,
        motions: np.ndarray | None = None,
        wrap: tuple[bool, bool] | None = None,
        device: str | torch.device = "cpu",
    ):
        self.device = torch.device(device)
        self.feats = torch.from_numpy(split.feats).to(self.device)  # (N, E, A, F) float16
        self._views = self.feats.view(-1, self.feats.shape[-1])  # the same memory, one row a view
        self.labels = torch.from_numpy(split.labs).to(self.device)
        self.ids = list(split.ids)  # where each instance came from (what a yardstick may look up)
        self.valid = None if split.valid is None else torch.from_numpy(split.valid).to(self.device)
        self.n_elev, self.n_azim = meta.grid.shape
        self.wrap_elev, self.wrap_azim = wrap if wrap is not None else (meta.grid.wrap_elev, meta.grid.wrap_azim)
        moves = meta.motions if motions is None else np.asarray(motions, dtype=np.int64).reshape(-1, 2)
        if len(moves) == 0:
            raise LarError("the motion set is empty")
        self.motions = torch.as_tensor(moves, dtype=torch.long, device=self.device)  # (M, 2)
        self.proprio_axis = meta.proprio_axis
        self.n_classes = len(meta.classes)
        every = self.pose(torch.arange(self.n_elev * self.n_azim, device=self.device))
        self._next = self._landing_table(every)  # (cells, M): where each move leads
        self._proprio = self._proprio_table(every)  # (cells, P)
        self.displacements = self._displacement_table(every)  # (cells, M, 2)

    def _landing_table(self, every: torch.Tensor) -> torch.Tensor:
        """(cells, M): the cell each move leads to from each pose of ``every``; each axis
        wraps or clamps at its edges as the grid says."""
        target = every[:, None, :] + self.motions[None, :, :]  # (cells, M, 2)
        elev, azim = target[..., 0], target[..., 1]
        elev = elev % self.n_elev if self.wrap_elev else elev.clamp(0, self.n_elev - 1)
        azim = azim % self.n_azim if self.wrap_azim else azim.clamp(0, self.n_azim - 1)
        return self.cell(torch.stack([elev, azim], dim=-1))

    def _displacement_table(self, every: torch.Tensor) -> torch.Tensor:
        """(cells, M, 2): the signed (d_elev, d_azim) each move really makes from each pose.

        On a clamped axis a move is cut short at the edge (+2 from the top row is 0); on a
        wrapped axis it is the shortest way round (+7 of 8 azimuths is -1; exactly half way
        keeps the move's own sign). So a move's size here is how far it takes the view.
        """
        landing = self.pose(self._next)  # (cells, M, 2)
        moved = landing - every[:, None, :]
        for axis, (wraps, size) in enumerate(((self.wrap_elev, self.n_elev), (self.wrap_azim, self.n_azim))):
            if wraps:
                step = self.motions[:, axis].expand_as(moved[..., axis])
                short = step.remainder(size)
                short = torch.where(2 * short > size, short - size, short)
                moved[..., axis] = torch.where((2 * short == size) & (step < 0), -short, short)
        return moved

    def _proprio_table(self, every: torch.Tensor) -> torch.Tensor:
        """(cells, P): the agent's knowledge of its own pose along the proprioceptive axis,
        scaled to [-1, 1] (P = 0 when the grid has no such axis)."""
        if self.proprio_axis == "none":
            return every.new_zeros((len(every), 0), dtype=torch.float32)
        axis, size = (0, self.n_elev) if self.proprio_axis == "elevation" else (1, self.n_azim)
        return (every[:, axis : axis + 1].float() / max(size - 1, 1)) * 2.0 - 1.0

    # -- sizes ----------------------------------------------------------------------------------
    @property
    def n_instances(self) -> int:
        return int(self.labels.shape[0])

    @property
    def n_moves(self) -> int:
        return int(self.motions.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.feats.shape[-1])

    @property
    def proprio_dim(self) -> int:
        return 0 if self.proprio_axis == "none" else 1

    @property
    def n_proprio_values(self) -> int:
        """How many poses proprioception tells apart: the length of its axis (1 without one)."""
        return {"none": 1, "elevation": self.n_elev, "azimuth": self.n_azim}[self.proprio_axis]

    # -- poses ----------------------------------------------------------------------------------
    def random_starts(self, instances: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """A uniformly random valid pose for each episode, (B, 2) long."""
        scores = torch.rand((len(instances), self.n_elev * self.n_azim), generator=generator, device=self.device)
        if self.valid is not None:
            scores = scores.masked_fill(~self.valid[instances].reshape(len(instances), -1), -1.0)
        return self.pose(scores.argmax(dim=1))

    def spread_starts(self, stride: int) -> torch.Tensor:
        """Every ``stride``-th elevation and azimuth, (S, 2): the fixed start set for evaluation."""
        elev = torch.arange(0, self.n_elev, stride, device=self.device)
        azim = torch.arange(0, self.n_azim, stride, device=self.device)
        grid = torch.cartesian_prod(elev, azim)
        return grid.reshape(-1, 2)

    def cell(self, poses: torch.Tensor) -> torch.Tensor:
        """The cell index of (..., 2) poses."""
        return poses[..., 0] * self.n_azim + poses[..., 1]

    def pose(self, cells: torch.Tensor) -> torch.Tensor:
        """The (..., 2) pose of cell indices."""
        return torch.stack([cells // self.n_azim, cells % self.n_azim], dim=-1)

    def move_cells(self, cells: torch.Tensor, move_idx: torch.Tensor) -> torch.Tensor:
        """Where moves lead (each axis wraps or clamps at its edges as the grid says): one
        table lookup; ``cells`` and ``move_idx`` broadcast."""
        return self._next[cells, move_idx]

    def move_mask_cells(self, instances: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, M) bool: which moves land on a view that exists (all of them without a mask)."""
        if self.valid is None:
            return torch.ones((len(instances), self.n_moves), dtype=torch.bool, device=self.device)
        return self.valid.view(self.n_instances, -1)[instances[:, None], self._next[cells]]

    def random_moves_cells(
        self, instances: torch.Tensor, cells: torch.Tensor, generator: torch.Generator
    ) -> torch.Tensor:
        """A uniformly random allowed move for each episode, (B,) long."""
        scores = torch.rand((len(instances), self.n_moves), generator=generator, device=self.device)
        if self.valid is not None:
            scores = scores.masked_fill(~self.move_mask_cells(instances, cells), -1.0)
        return scores.argmax(dim=1)

    # -- what the agent senses ------------------------------------------------------------------
    def observe_cells(self, instances: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """The feature vectors seen at ``cells``, (B, F) float32: a row gather, faster than
        indexing the 4-D grid."""
        return self.stored_views(self.first_rows(instances) + cells).float()

    def first_rows(self, instances: torch.Tensor) -> torch.Tensor:
        """Each instance's first row in the table of all views; add a cell to name its view."""
        return instances * (self.n_elev * self.n_azim)

    def stored_views(self, rows: torch.Tensor) -> torch.Tensor:
        """The views at rows of the table of all views, (B, F), as stored (float16).

        A rollout gathers these and lets its first arithmetic op convert them: one op less per step.
        """
        return self._views.index_select(0, rows)

    def proprio_cells(self, cells: torch.Tensor) -> torch.Tensor:
        """The agent's knowledge of its own pose along the proprioceptive axis, scaled to
        [-1, 1], (B, P): one table lookup."""
        return self._proprio[cells]

    def proprio_index_cells(self, cells: torch.Tensor) -> torch.Tensor:
        """The index along the proprioceptive axis of ``cells`` (0 without one): what the agent
        knows of its pose, as an integer in [0, n_proprio_values)."""
        if self.proprio_axis == "none":
            return torch.zeros_like(cells)
        return cells // self.n_azim if self.proprio_axis == "elevation" else cells % self.n_azim

    def move_vectors(self, taken: torch.Tensor) -> torch.Tensor:
        """(B, T, 2) float: the (d_elev, d_azim) of the move that led to each view, from the
        (B, T-1) indices of the moves taken; zeros for the first view, which no move led to."""
        first = torch.zeros((len(taken), 1, 2), dtype=torch.float32, device=self.device)
        return torch.cat([first, self.motions[taken].float()], dim=1)
