"""What every method provides: training into a run directory, and an agent that acts.

A *method* (a row of the paper's Table 1) is a small module registered by name. Training writes
a run directory (see :mod:`lar_cli.core.runs`); evaluation loads the run's :class:`Agent` and asks it
for rollouts. Every agent answers the same question — the class log-posterior after each of the
T views and the poses it visited — so one evaluation serves learned policies, random baselines
and the prior information-theoretic methods alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, ClassVar, Protocol

import torch

from lar_cli.core.runs import RunDir
from lar_cli.data.viewgrid import ViewGridMeta
from lar_cli.env import ViewGridEnv
from lar_cli.training.configs import Config
from lar_cli.training.context import TrainContext
from lar_cli.training.loop import Recipe


@dataclass
class Rollout:
    """The outcome of a batch of episodes."""

    log_probs: torch.Tensor  # (B, T, C): the class log-posterior believed after each step
    poses: torch.Tensor  # (B, T, 2): the (elevation, azimuth) index visited at each step


class Agent(Protocol):
    """Something that looks around a view grid and names what it sees."""

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        """Run one episode per (instance, start pose) for T steps."""
        ...


class Group(str, Enum):
    """The results table's blocks of rows, in table order: the key a record stores (and ``lar
    reproduce --methods`` takes), the heading, and whether a row of it can be a column's best."""

    label: str
    ranked: bool

    def __new__(cls, key: str, label: str, ranked: bool = True) -> Group:
        member = str.__new__(cls, key)
        member._value_, member.label, member.ranked = key, label, ranked
        return member

    PASSIVE = "passive", "Passive"
    RANDOM = "random", "Random views"
    HEURISTIC = "heuristic", "Heuristic"
    PRIOR = "prior", "Prior active"
    OURS = "ours", "Ours"
    TRANSFER = "transfer", "Look-around policy (transferred)"
    # a yardstick that is no method (the built-in benchmark's oracle): shown, never the best
    REFERENCE = "reference", "Reference (not a method: knows the scene)", False
    LOOKAROUND = "lookaround", "Look-around"


class Method:
    """Base class of a registered method. Subclasses set the class attributes and override."""

    name: ClassVar[str]
    label: ClassVar[str]  # the row name in the results table
    group: ClassVar[Group]  # the block of the table its row is in
    readout_of: ClassVar[str | None] = None  # evaluated from another method's trained run
    # What its runs are scored on: "recognition" (accuracy after each step; the agent's
    # rollout) or "completion" (the look-around task's error; the agent's complete)
    task: ClassVar[str] = "recognition"
    # A method whose training reads a finished run of another method of the same seed and data
    # (the transferred look-around policy needs a "look-around" run): lar reproduce trains that
    # one first and passes it on.
    needs: ClassVar[str | None] = None
    # Whether training uses the episode length T (a reward at T, a memory of T steps). False: one
    # run serves every column, so ``lar reproduce --per-T`` does not train it again for each T.
    depends_on_T: ClassVar[bool] = True
    # Whether the row is its moves: a readout that only swaps in a walk of its own (the oracle's)
    # shown random moves would be its run's row again under its own name, so ``lar eval --moves
    # random`` gives it no row.
    row_is_its_moves: ClassVar[bool] = False
    # Its options: ``config_class.for_kind(kind)`` are the defaults, and building one validates
    # it, so a bad --set is refused before the driver writes anything.
    config_class: ClassVar[type[Config]]
    # A method trained on the shared network declares its recipe instead: the recipe's config is
    # its config_class (and the parts of its network), so the two cannot disagree.
    recipe: ClassVar[Recipe | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """A class that declares a recipe takes its config_class from it (and may not declare one)."""
        super().__init_subclass__(**kwargs)
        if "recipe" in vars(cls):
            if "config_class" in vars(cls):
                raise TypeError(f"{cls.__name__}: its options are its recipe's config; declare them once, there")
            cls.config_class = cls.recipe.config

    def train(self, context: TrainContext) -> None:
        """Train into ``context.run``, resumable from its last checkpoint."""
        raise NotImplementedError

    requires: ClassVar[str] = ""  # what a file must record for applies_to, in words (errors say it)

    def applies_to(self, meta: ViewGridMeta) -> bool:
        """Whether this method can be evaluated on data like ``meta`` (all methods but a few
        yardsticks that need what only some files record)."""
        return True

    def load_agent(self, run: RunDir, device: str = "cpu") -> Agent:
        """The trained agent of ``run`` (checkpoints are loaded with ``weights_only=True``)."""
        raise NotImplementedError
