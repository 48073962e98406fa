"""Large moves: the recurrent system of random-recurrent with every move the largest one.

The large-action baseline of Jayaraman & Grauman (CVPR 2018): a policy that ignores what it
sees and always takes the move that takes the view farthest, so that its T views are as spread
out as one fixed rule can make them. Ties and direction (:func:`lar_cli.models.walks.large_moves`):
a heading per axis, up and right at the start, that turns when an edge cuts the move that way
short; so on SUN360's grid it climbs or descends two elevations a step, bouncing at the top
and bottom rows, while turning three azimuths the same way every step. Sensor, aggregator,
classifiers, options and training are random-recurrent's; the classifiers are trained on the
large-move episodes they will be asked about.
"""

from lar_cli.methods.base import Group
from lar_cli.methods.neural import NeuralMethod
from lar_cli.methods.registry import register
from lar_cli.training.configs import MemoryConfig
from lar_cli.training.loop import Recipe


@register
class LargeMoves(NeuralMethod):
    name = "large-moves"
    label = "Large moves"
    group = Group.HEURISTIC
    recipe = Recipe(MemoryConfig, moves="large-moves")
