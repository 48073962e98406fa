"""Look-ahead active RNN: the active RNN plus LOOKAHEAD's forecast loss weighted by lambda."""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import LookaheadConfig
from lar_cli.training.loop import Recipe


@register
class LookaheadActiveRNN(NeuralMethod):
    name = "lookahead-active-rnn"
    label = "Look-ahead active RNN"
    group = Group.OURS
    recipe = Recipe(LookaheadConfig)
