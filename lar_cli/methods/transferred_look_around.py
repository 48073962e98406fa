"""Look-around policies transferred to recognition (lar_cli.training.transfer; ``lar train
--method transferred-look-around --policy-from RUN``, RUN a finished ``look-around`` run on the
same data file): frozen, the recogniser learns on the views the look-around policy chooses;
fine-tuned, the recogniser starts from the look-around model and the recognition objective
trains all of it, its policy included."""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import FineTuneConfig, TransferConfig
from lar_cli.training.loop import Recipe


@register
class TransferredLookAround(NeuralMethod):
    name = "transferred-look-around"
    label = "Look-around policy, frozen"
    group = Group.TRANSFER
    recipe = Recipe(TransferConfig, moves="transferred")
    needs = "look-around"


@register
class FineTunedLookAround(NeuralMethod):
    name = "fine-tuned-look-around"
    label = "Look-around policy, fine-tuned"
    group = Group.TRANSFER
    recipe = Recipe(FineTuneConfig)
    needs = "look-around"
