"""Random views (average): the single-view net on T views reached by random moves, averaged.

Nothing of its own is trained: it reads the ``single-view`` run, replacing "stay at the first
view" by uniformly random moves and averaging the class likelihoods over the views so far.
"""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import NeuralConfig
from lar_cli.training.loop import Recipe


@register
class RandomAverage(NeuralMethod):
    name = "random-average"
    label = "Random views (average)"
    group = Group.RANDOM
    readout_of = "single-view"
    recipe = Recipe(NeuralConfig, moves="random", readout="average")
    policy_override = "random"
