"""Oracle moves: random-recurrent's recogniser shown the views the built-in benchmark's oracle picks.

No agent could run this row: the oracle (:mod:`lar_cli.data.synthetic.oracle`) reads where each
scene's objects are, which no agent sees, and follows the pointers from what it has seen to
the partner objects. It is the yardstick of benchmark v2: how far a policy that *uses* its views
could get with the same recogniser, against the content-blind rows (random, large moves, best
open loop) and the learned policies. It reads a random-recurrent run: the sensor, aggregator
and classifiers were trained on random tours, not on the oracle's, so the row measures the
views chosen, not a recogniser fitted to them (a learned policy's recogniser is). Only files
that record their scenes have it: the built-in benchmark v2 (prepared from its panoramas, or
features-only); the table leaves it out elsewhere.
"""

from __future__ import annotations

from functools import lru_cache

import torch

from lar_cli.core.runs import RunDir
from lar_cli.data.synthetic import has_scene_layouts, oracle_tours, scene_layouts
from lar_cli.data.synthetic.oracle import landing_cells
from lar_cli.data.viewgrid import ViewGridMeta, open_viewgrid
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod, RecognizerAgent
from lar_cli.methods.registry import register
from lar_cli.training.configs import MemoryConfig
from lar_cli.training.loop import Recipe, load_model


class OracleWalk:
    """The oracle's moves as a walk: the (B, T-1) moves between the cells it visits."""

    def __init__(self, meta: ViewGridMeta):
        self.meta = meta
        self._layouts = lru_cache(maxsize=4)(lambda ids: scene_layouts(meta, ids))

    def __call__(
        self, env: ViewGridEnv, instances: torch.Tensor, cells: torch.Tensor, T: int, generator: torch.Generator
    ) -> torch.Tensor:
        motions = env.motions.cpu().numpy()
        layout = self._layouts(tuple(env.ids))  # the env's scenes, in its instance order
        tours = oracle_tours(layout, self.meta.grid, motions, instances.cpu().numpy(), cells.cpu().numpy(), T)
        landing = landing_cells(self.meta.grid, motions)  # (cells, M)
        # the first move from c_t that lands on c_{t+1} (the oracle chose among landings)
        moves = (landing[tours[:, :-1]] == tours[:, 1:, None]).argmax(axis=2)
        return torch.as_tensor(moves, dtype=torch.long, device=cells.device)


@register
class OracleMoves(NeuralMethod):
    name = "oracle-moves"
    label = "Oracle moves (random-recurrent's recogniser)"
    group = Group.REFERENCE
    readout_of = "random-recurrent"
    row_is_its_moves = True
    recipe = Recipe(MemoryConfig, moves="random")
    requires = "the scene layouts only the built-in benchmark (version 2) records"

    def applies_to(self, meta: ViewGridMeta) -> bool:
        return has_scene_layouts(meta)

    def load_agent(self, run: RunDir, device: str = "cpu") -> RecognizerAgent:
        walk = OracleWalk(open_viewgrid(run.read_config()["data"], splits=()).meta)
        return RecognizerAgent(load_model(run, "best", device), self.recipe.readout, walk)
