"""Active RNN: SENSOR, AGGREGATOR, ACTOR and CLASSIFIERs trained by softmax loss + REINFORCE."""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import PolicyConfig
from lar_cli.training.loop import Recipe


@register
class ActiveRNN(NeuralMethod):
    name = "active-rnn"
    label = "Active RNN"
    group = Group.OURS
    recipe = Recipe(PolicyConfig)
