"""The oracle of benchmark v2: a policy that knows how the scenes were made.

It is the yardstick a learned policy is measured against (how much of what a view tells about
where to look next it uses), and no method: it reads the scene's layout, which no agent sees.
Its rule, step by step:

* an object counts as *seen* once a view so far looked within ``seen_within_deg`` of it;
* if a seen category object points to a partner not seen yet, take the move whose view looks
  closest to that partner (the nearest one, when there are several);
* otherwise search: take the move whose view looks farthest from every view so far, among
  those looking within ``SEARCH_BAND_DEG`` of the horizon (any move, if none does): measured,
  that finds first objects sooner than searching the whole +-60 deg band they lie in.

So it finds a category's first object as a systematic search would and then follows the
pointers: the three objects of a category in three views once one is met.
"""

from __future__ import annotations

import numpy as np

from lar_cli.data.synthetic.common import unit_vectors, view_directions
from lar_cli.data.synthetic.v2 import VISIBILITY_DEG, CueLayout
from lar_cli.data.viewgrid import GridSpec

SEARCH_BAND_DEG = 30.0  # where the search looks: the rows around the horizon
SEEN_WITHIN_DEG = 2.0 * VISIBILITY_DEG  # the object still shows at 0.14 of its full strength there


def landing_cells(grid: GridSpec, motions: np.ndarray) -> np.ndarray:
    """(cells, M): the cell each move leads to from each cell (``elevation * n_azim + azimuth``);
    an axis wraps or clamps at its edges as the grid says, as in the environment."""
    n_elev, n_azim = grid.shape
    elev, azim = np.divmod(np.arange(n_elev * n_azim), n_azim)
    to_elev = elev[:, None] + motions[None, :, 0]
    to_azim = azim[:, None] + motions[None, :, 1]
    to_elev = to_elev % n_elev if grid.wrap_elev else np.clip(to_elev, 0, n_elev - 1)
    to_azim = to_azim % n_azim if grid.wrap_azim else np.clip(to_azim, 0, n_azim - 1)
    return to_elev * n_azim + to_azim


def oracle_tours(
    layout: CueLayout,
    grid: GridSpec,
    motions: np.ndarray,
    instances: np.ndarray,
    starts: np.ndarray,
    steps: int,
    seen_within_deg: float = SEEN_WITHIN_DEG,
) -> np.ndarray:
    """(B, steps) the cells the oracle visits in episode b (instance ``instances[b]`` of
    ``layout``, starting at cell ``starts[b]``), the start first."""
    views = view_directions(grid).reshape(-1, 3)  # (cells, 3)
    landing = landing_cells(grid, np.asarray(motions, dtype=np.int64))
    near = np.cos(np.radians(seen_within_deg))
    everything = unit_vectors(layout.lon_deg, layout.lat_deg)  # (N, k, 3)
    in_band = np.abs(np.degrees(np.arcsin(np.clip(views[:, 1], -1, 1)))) <= SEARCH_BAND_DEG + 1e-6
    objects = everything[instances]  # (B, k, 3)
    partner = layout.partner[instances]
    episodes = np.arange(len(instances))
    cells = [np.asarray(starts, dtype=np.int64)]
    seen = np.einsum("bd,bkd->bk", views[cells[0]], objects) >= near
    for _ in range(1, steps):
        options = landing[cells[-1]]  # (B, M)
        wanted = _unseen_partners(seen, partner)
        closeness = np.einsum("bmd,bkd->bmk", views[options], objects)
        to_partner = np.where(wanted[:, None, :], closeness, -np.inf).max(axis=2)
        visited = views[np.stack(cells, axis=1)]  # (B, t, 3)
        novelty = -np.einsum("bmd,btd->bmt", views[options], visited).max(axis=2) + 4.0 * in_band[options]
        score = np.where(wanted.any(axis=1)[:, None], to_partner, novelty)
        cells.append(options[episodes, score.argmax(axis=1)])
        seen |= np.einsum("bd,bkd->bk", views[cells[-1]], objects) >= near
    return np.stack(cells, axis=1)


def _unseen_partners(seen: np.ndarray, partner: np.ndarray) -> np.ndarray:
    """(B, k) the objects a seen category object points to that are not seen themselves."""
    wanted = np.zeros_like(seen)
    rows, cols = np.nonzero(seen & (partner >= 0))
    wanted[rows, partner[rows, cols]] = True
    return wanted & ~seen
