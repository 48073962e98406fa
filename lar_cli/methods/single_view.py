"""Single view (neural net): SENSOR + CLASSIFIER on one view, pose-agnostic.

Trained on views from random poses (every view of an episode is a training example); at test
time it answers from the starting view alone, so its accuracy is the same at every step.
"""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import NeuralConfig
from lar_cli.training.loop import Recipe


@register
class SingleView(NeuralMethod):
    name = "single-view"
    label = "Single view (neural net)"
    group = Group.PASSIVE
    recipe = Recipe(NeuralConfig, moves="random", readout="first")
    depends_on_T = (
        False  # learns from single views (T only sets how many an episode gives); kept on the first's accuracy
    )
