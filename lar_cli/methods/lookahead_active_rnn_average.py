"""Look-ahead active RNN + average: the trained look-ahead model, per-step outputs averaged."""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import LookaheadConfig
from lar_cli.training.loop import Recipe


@register
class LookaheadActiveRNNAverage(NeuralMethod):
    name = "lookahead-active-rnn-average"
    label = "Look-ahead active RNN + average"
    group = Group.OURS
    readout_of = "lookahead-active-rnn"
    recipe = Recipe(LookaheadConfig, readout="average")
