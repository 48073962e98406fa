"""What the neural rows of the table share: one model, one training loop, a few options.

A neural method is a :class:`~lar_cli.training.loop.Recipe` (learned or random policy, with or
without memory and LOOKAHEAD) plus a readout; everything else lives in lar_cli.models and
lar_cli.training. A readout method (``readout_of`` set) trains nothing: it reads the parent
method's trained model in its own way.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from lar_cli.core.runs import RunDir
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Method, Rollout
from lar_cli.models import ActiveRecognizer, answer
from lar_cli.models.walks import Walk
from lar_cli.training.context import TrainContext
from lar_cli.training.loop import Recipe, fit, load_model


class RecognizerAgent:
    """The :class:`~lar_cli.methods.base.Agent` of a trained network, read out one way."""

    def __init__(self, model: ActiveRecognizer, readout: str = "step", policy: str | Walk | None = None):
        self.model = model
        self.readout = readout
        self.policy = policy

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        """Episodes from ``starts``; without a generator, random choices use a fixed seed (0)."""
        if generator is None:
            generator = torch.Generator(env.device).manual_seed(0)
        self.model.to(env.device)
        log_probs, poses, _ = answer(
            self.model, env, instances, starts, T, greedy, generator, self.readout, self.policy
        )
        return Rollout(log_probs=log_probs, poses=poses)


class NeuralMethod(Method):
    """A row of the table produced by the shared network; subclasses set the recipe (whose
    config is the method's options)."""

    recipe: ClassVar[Recipe]
    policy_override: ClassVar[str | None] = None  # e.g. random moves for a single-view net

    def train(self, context: TrainContext) -> None:
        fit(context, self.recipe)

    def load_agent(self, run: RunDir, device: str = "cpu") -> RecognizerAgent:
        return RecognizerAgent(load_model(run, "best", device), self.recipe.readout, self.policy_override)
