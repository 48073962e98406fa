"""Chance: always answer the training set's most frequent class (the paper's "Chance" row).

On SUN360 the paper's 14.08% is the majority-class rate, so this is what we report too.
"""

from __future__ import annotations

import torch

from lar_cli.core.runs import RunDir
from lar_cli.env import ViewGridEnv
from lar_cli.methods.base import Group, Method, Rollout
from lar_cli.methods.registry import register
from lar_cli.training.configs import Config
from lar_cli.training.context import TrainContext


class FixedBeliefAgent:
    """Ignores every view and answers every episode with one fixed belief (class log-probabilities)."""

    def __init__(self, log_belief: torch.Tensor):
        self.log_belief = log_belief

    def rollout(
        self,
        env: ViewGridEnv,
        instances: torch.Tensor,
        starts: torch.Tensor,
        T: int,
        greedy: bool = True,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        batch = len(instances)
        log_probs = self.log_belief.to(env.device).expand(batch, T, -1).clone()
        return Rollout(log_probs=log_probs, poses=starts[:, None, :].expand(batch, T, 2).clone())


def class_frequencies(labels: torch.Tensor, n_classes: int) -> torch.Tensor:
    """Each class's share of a label vector, (C,)."""
    return torch.bincount(labels, minlength=n_classes).float() / max(len(labels), 1)


FREQUENCIES_KEY = "prior"  # the checkpoint's key of the class frequencies, the one every run has saved them under


@register
class Chance(Method):
    name = "chance"
    label = "Chance"
    group = Group.PASSIVE
    config_class = Config  # no options
    depends_on_T = False  # the training set's class frequencies

    def train(self, context: TrainContext) -> None:
        frequencies = class_frequencies(torch.from_numpy(context.train.labs), len(context.meta.classes))
        context.run.save_checkpoint("best", {FREQUENCIES_KEY: frequencies})
        context.run.save_checkpoint("last", {FREQUENCIES_KEY: frequencies})

    def load_agent(self, run: RunDir, device: str = "cpu") -> FixedBeliefAgent:
        frequencies = run.load_checkpoint("best")[FREQUENCIES_KEY]
        majority = torch.full_like(frequencies, -1e9)
        majority[frequencies.argmax()] = 0.0  # all mass on the majority class
        return FixedBeliefAgent(torch.log_softmax(majority, dim=0))
