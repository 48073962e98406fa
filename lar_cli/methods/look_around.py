"""The look-around rows: a policy trained to complete the view grid, and the controls the papers
compare it with (docs/lookaround.md).

Their runs are scored by the completion error of :mod:`lar_cli.training.completion` after each
step, not by accuracy, so they make a table of their own (``task = "completion"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import ClassVar, cast

import torch

from lar_cli.core.errors import LarError
from lar_cli.core.runs import RunDir
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Group, Method
from lar_cli.methods.registry import register
from lar_cli.models import ActiveRecognizer
from lar_cli.models.walks import PeekSaliency, Walk
from lar_cli.training.completion import (
    completed_grid,
    completion_error_per_step,
    fit_completion,
)
from lar_cli.training.completion_targets import env_thumbnails, grid_targets
from lar_cli.training.configs import CompletionConfig, LookAroundConfig
from lar_cli.training.context import TrainContext
from lar_cli.training.loop import Recipe, load_model
from lar_cli.training.sidekick import load_sidekick, view_informativeness


@dataclass
class Completion:
    """The outcome of a batch of look-around episodes."""

    errors: torch.Tensor  # (B, T): the completion's error x 1000 after each step, seen views pasted
    poses: torch.Tensor  # (B, T, 2): the pose of each view


class CompletionAgent:
    """A trained look-around model, asked how well it completes the grid after each step."""

    def __init__(
        self,
        model: ActiveRecognizer,
        steps: int | None = None,
        policy: Walk | None = None,
        data: str | Path | None = None,
    ):
        self.model = model
        self.steps = steps  # the one-view control looks once, whatever T
        self.policy = policy  # a walk in place of the model's own policy (peek-saliency)
        self.data = data  # the run's data file: where a pixel model's targets, the thumbnails, are read
        self._targets: tuple[ViewGridEnv, torch.Tensor] | None = None

    @property
    def pixels(self) -> bool:
        """Whether the model completes the views' pixels (its targets are the thumbnails)."""
        return self.model.decoder.target == "pixels"

    def targets(self, env: ViewGridEnv) -> torch.Tensor:
        """Every view's target on ``env``'s split, computed once per environment (the last one
        is kept with its targets, so a new environment is never taken for it); a pixel model's
        from the thumbnails of the split of ``data`` that ``env`` holds."""
        if self._targets is None or self._targets[0] is not env:
            if self.pixels and self.data is None:
                raise LarError("a pixel look-around agent needs its data file to read the views' thumbnails")
            thumbnails = env_thumbnails(self.data, env) if self.pixels and self.data is not None else None
            self._targets = (env, grid_targets(self.model.decoder, env, thumbnails))
        return self._targets[1]

    def _episodes(self, env: ViewGridEnv, T: int, generator: torch.Generator | None) -> tuple[torch.Generator, int]:
        """The model on ``env``'s device, the episodes' generator (seed 0 unless given) and how
        many steps it looks (the one-view control: one, whatever T)."""
        self.model.to(env.device)
        steps = T if self.steps is None else min(self.steps, T)
        return generator or torch.Generator(env.device).manual_seed(0), steps

    def completed_grid(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, V, D): the grid as completed after the last step (seen views pasted in), in the
        grid's own cells; the episodes of :meth:`complete` from a generator in the same state."""
        generator, steps = self._episodes(env, T, generator)
        grid, _ = completed_grid(
            self.model, env, self.targets(env), instances, starts, steps, greedy, generator, self.policy
        )
        return grid

    def complete(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> Completion:
        generator, steps = self._episodes(env, T, generator)
        errors, poses = completion_error_per_step(
            self.model, env, self.targets(env), instances, starts, steps, greedy, generator, self.policy
        )
        if steps < T:  # no more views: the completion stays as it is
            errors, poses = errors[:, -1:].expand(-1, T), poses[:, -1:].expand(-1, T, -1)
        return Completion(errors=errors, poses=poses)


class LookAroundMethod(Method):
    """A look-around row: the recipe's policy, a decoder trained on its episodes."""

    task = "completion"
    group = Group.LOOKAROUND
    recipe: ClassVar[Recipe]
    steps: ClassVar[int | None] = None  # train (and look) for this many steps instead of T

    def train(self, context: TrainContext) -> None:
        fit_completion(context, self.recipe, self.steps)

    def load_agent(self, run: RunDir, device: str = "cpu") -> CompletionAgent:
        return CompletionAgent(load_model(run, "best", device), self.steps, data=run.read_config().get("data"))


@register
class LookAroundOneView(LookAroundMethod):
    name = "look-around-one-view"
    label = "One view"
    recipe = Recipe(CompletionConfig, moves="random")
    steps = 1
    depends_on_T = False


@register
class LookAroundRandom(LookAroundMethod):
    name = "look-around-random"
    label = "Random moves"
    recipe = Recipe(CompletionConfig, moves="random")


@register
class LookAroundLargeMoves(LookAroundMethod):
    name = "look-around-large-moves"
    label = "Large moves"
    recipe = Recipe(CompletionConfig, moves="large-moves")


@register
class LookAroundBestOpenLoop(LookAroundMethod):
    """Best open-loop for completion: a fixed move per start value and step, chosen greedily on
    validation by the completion error it leaves, epoch by epoch with the decoder trained on
    the table's episodes (as recognition's ``best-open-loop``, :mod:`lar_cli.training.open_loop`)."""

    name = "look-around-best-open-loop"
    label = "Best open-loop"
    recipe = Recipe(CompletionConfig, moves="open-loop")


@register
class LookAroundPeekSaliency(LookAroundMethod):
    """Peek-saliency: the decoder of a look-around-random run, shown the views
    :class:`~lar_cli.models.walks.PeekSaliency` picks (a control that peeks, not an agent)."""

    name = "look-around-peek-saliency"
    label = "Peek-saliency (random moves' decoder)"
    readout_of = "look-around-random"
    recipe = Recipe(CompletionConfig, moves="random")

    def load_agent(self, run: RunDir, device: str = "cpu") -> CompletionAgent:
        model = load_model(run, "best", device)
        walk = PeekSaliency(model.sensor.feat_mean, model.sensor.feat_scale)
        return CompletionAgent(model, policy=walk, data=run.read_config().get("data"))


@register
class LookAround(LookAroundMethod):
    name = "look-around"
    label = "Look-around policy (learned)"
    recipe = Recipe(LookAroundConfig)

    def train(self, context: TrainContext) -> None:
        """As every look-around row, with the reward sidekick where ``sidekick_from`` names one."""
        config = cast(LookAroundConfig, context.config)
        informativeness_of = None
        if config.sidekick_from:
            sidekick = load_sidekick(config.sidekick_from, context.data_sha256, context.device)
            informativeness_of = partial(view_informativeness, sidekick)
        fit_completion(context, self.recipe, informativeness_of=informativeness_of)
