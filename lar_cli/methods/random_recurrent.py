"""Random views (recurrent): the full recurrent system with the ACTOR replaced by random moves."""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import MemoryConfig
from lar_cli.training.loop import Recipe


@register
class RandomRecurrent(NeuralMethod):
    name = "random-recurrent"
    label = "Random views (recurrent)"
    group = Group.RANDOM
    recipe = Recipe(MemoryConfig, moves="random")
