"""The environment of moves: wrapping, clamping, masks, starts, observations, proprioception."""

from __future__ import annotations

import numpy as np
import torch

from lar_cli.data.motions import axis_motions, block_motions
from lar_cli.data.viewgrid import GridSpec, SplitData, ViewGridMeta
from lar_cli.env import ViewGridEnv


def _env(wrap=(False, True), valid=None, n_elev=4, n_azim=6) -> ViewGridEnv:
    meta = ViewGridMeta(
        dataset="toy",
        grid=GridSpec(tuple(range(n_elev)), tuple(range(n_azim)), *wrap),
        classes=["a", "b"],
        feature_dim=3,
        motions=block_motions(1, 1),
        default_T=3,
    )
    feats = np.arange(2 * n_elev * n_azim * 3, dtype=np.float16).reshape(2, n_elev, n_azim, 3)
    return ViewGridEnv(SplitData(feats, np.array([0, 1]), ["p", "q"], valid=valid), meta)


def test_motion_sets_match_the_paper():
    sun = block_motions(2, 3)
    assert sun.shape == (35, 2) and [0, 0] in sun.tolist()
    assert sun[:, 0].min() == -2 and sun[:, 1].max() == 3
    germs = axis_motions(2)
    assert germs[:, 0].tolist() == [0] * 5 and germs[:, 1].tolist() == [-2, -1, 0, 1, 2]


def test_azimuth_wraps_and_elevation_clamps():
    env = _env(wrap=(False, True))
    move = {tuple(m): i for i, m in enumerate(env.motions.tolist())}
    cells = env.cell(torch.tensor([[0, 0], [3, 5]]))
    down_left = env.move_cells(cells[:1], torch.tensor([move[(-1, -1)]]))
    assert env.pose(down_left).tolist() == [[0, 5]]  # azimuth wrapped to the far side, elevation clamped
    up_right = env.move_cells(cells[1:], torch.tensor([move[(1, 1)]]))
    assert env.pose(up_right).tolist() == [[3, 0]]


def test_wrap_override_is_respected():
    env = _env(wrap=(False, True))
    env_wrapped = ViewGridEnv(
        SplitData(env.feats.numpy(), np.array([0, 1]), ["p", "q"]),
        ViewGridMeta(
            "toy", GridSpec((0, 1, 2, 3), tuple(range(6)), False, True), ["a", "b"], 3, block_motions(1, 1), 3
        ),
        wrap=(True, False),
    )
    move = {tuple(m): i for i, m in enumerate(env_wrapped.motions.tolist())}
    out = env_wrapped.move_cells(torch.tensor([0]), torch.tensor([move[(-1, -1)]]))
    assert env_wrapped.pose(out).tolist() == [[3, 0]]


def test_observe_gathers_the_right_view():
    env = _env()
    got = env.observe_cells(torch.tensor([1, 0]), env.cell(torch.tensor([[2, 3], [0, 1]])))
    assert got.dtype == torch.float32
    np.testing.assert_array_equal(got[0].numpy(), env.feats[1, 2, 3].float().numpy())
    np.testing.assert_array_equal(got[1].numpy(), env.feats[0, 0, 1].float().numpy())


def test_invalid_views_are_never_started_on_or_moved_to():
    valid = np.zeros((2, 4, 6), dtype=bool)
    valid[:, 1, 2:4] = True  # only two views exist per instance
    env = _env(valid=valid)
    gen = torch.Generator().manual_seed(0)
    instances = torch.tensor([0, 1] * 50)
    starts = env.random_starts(instances, gen)
    assert set(map(tuple, starts.tolist())) <= {(1, 2), (1, 3)}
    cells = env.cell(starts)
    for _ in range(5):
        cells = env.move_cells(cells, env.random_moves_cells(instances, cells, gen))
        assert set(map(tuple, env.pose(cells).tolist())) <= {(1, 2), (1, 3)}


def test_random_starts_are_seeded_and_spread():
    env = _env()
    instances = torch.zeros(2000, dtype=torch.long)
    a = env.random_starts(instances, torch.Generator().manual_seed(3))
    b = env.random_starts(instances, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert len(set(map(tuple, a.tolist()))) == 24  # every pose of the 4x6 grid gets used


def test_proprioception_and_spread_starts():
    env = _env()
    assert env.proprio_cells(env.cell(torch.tensor([[0, 1], [3, 2]]))).squeeze(1).tolist() == [-1.0, 1.0]
    assert env.spread_starts(2).tolist() == [[0, 0], [0, 2], [0, 4], [2, 0], [2, 2], [2, 4]]


def test_every_move_from_every_cell_lands_where_the_grid_says():
    for wrap in ((False, True), (True, False)):
        env = _env(wrap=wrap)
        for cell in range(4 * 6):
            elev, azim = divmod(cell, 6)
            for m, (de, da) in enumerate(env.motions.tolist()):
                e = (elev + de) % 4 if wrap[0] else min(max(elev + de, 0), 3)
                a = (azim + da) % 6 if wrap[1] else min(max(azim + da, 0), 5)
                assert env.move_cells(torch.tensor(cell), torch.tensor(m)).item() == e * 6 + a
