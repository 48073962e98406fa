"""Best open-loop: the strongest policy that does not look, chosen on validation.

Its moves form a fixed table: one move per start proprioception value (the elevation a SUN360
episode starts at, the arm position of a GERMS one) and step, the same whatever the views show.
Training alternates, epoch by epoch, between the two things it chooses (block coordinate
ascent): an epoch trains the recurrent model of random-recurrent (same sensor, aggregator,
classifiers, options and loss) on episodes that follow the current table — random moves in the
first epoch, before there is one — and then the table is chosen again, greedily step by step,
on the run's fixed validation episodes with the model just trained
(:func:`lar_cli.training.open_loop.choose_open_loop`; about (T-1)/2 + M (T-1)/T validation
passes, M the number of moves). The epoch's validation accuracy is the new table's, early
stopping and the best checkpoint follow it, and the table is saved with the weights (the
model's ``open_loop`` buffer), so evaluation replays exactly the chosen moves. The test split
is never read.
"""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import MemoryConfig
from lar_cli.training.loop import Recipe


@register
class BestOpenLoop(NeuralMethod):
    name = "best-open-loop"
    label = "Best open-loop"
    group = Group.HEURISTIC
    recipe = Recipe(MemoryConfig, moves="open-loop")
