"""benchmark.env.render: frame shape, orientation ([y, x], y down) and colours on a tiny hand-made world."""
from __future__ import annotations

import numpy as np
import pytest

from benchmark.env import Action, Scenario, WorldConfig, reset, step
from benchmark.env.render import PALETTE, render_rgb

M = 8
CONFIG = WorldConfig(size=M)


def tiny_state():
    """8x8: landing zone x 0..2, y 0..1; obstacles at (3, 0) (seen at reset) and (6, 6) (unseen).

    UAV 0 starts at (2, 0), UAV 1 at (0, 1); radius 1: x 1..3 of y 0..1 and x 0..1 of y 0..2 are explored.
    """
    obstacles = np.zeros((M, M), dtype=bool)
    obstacles[0, 3] = True
    obstacles[6, 6] = True
    landing = np.zeros((M, M), dtype=bool)
    landing[0:2, 0:3] = True
    sc = Scenario(obstacles, landing, starts=((2, 0), (0, 1)), energies=(20, 20))
    return reset([sc], CONFIG)


def cell(img, x, y, scale, dx=None, dy=None):
    """Pixel of cell (x, y) at offset (dx, dy) inside the cell (centre by default)."""
    dx = scale // 2 if dx is None else dx
    dy = scale // 2 if dy is None else dy
    return tuple(int(v) for v in img[y * scale + dy, x * scale + dx])


@pytest.mark.parametrize("scale", [1, 4, 8])
def test_shape_and_dtype(scale):
    img = render_rgb(tiny_state(), 0, scale)
    assert img.shape == (M * scale, M * scale, 3)
    assert img.dtype == np.uint8


def test_terrain_colours():
    img = render_rgb(tiny_state(), scale=8)
    assert cell(img, 1, 0, 8) == PALETTE["landing_zone"]          # landing cell without a UAV
    assert cell(img, 3, 0, 8) == PALETTE["obstacle"]              # seen obstacle
    assert cell(img, 1, 2, 8) == PALETTE["explored"]              # seen free cell
    assert cell(img, 7, 7, 8) == PALETTE["unexplored"]            # unseen free cell
    assert cell(img, 6, 6, 8) == PALETTE["unexplored"]            # unseen obstacle looks unexplored
    assert len({PALETTE[k] for k in ("unexplored", "explored", "obstacle", "landing_zone", "crashed")}) == 5


def test_uav_colours_and_orientation():
    img = render_rgb(tiny_state(), scale=8)
    assert cell(img, 2, 0, 8) == PALETTE["uav"][0]                # UAV 0 at (x=2, y=0): row 0, column 2
    assert cell(img, 0, 1, 8) == PALETTE["uav"][1]
    assert cell(img, 0, 2, 8) != PALETTE["uav"][0]                # the transposed cell holds no UAV
    assert cell(img, 2, 0, 8, dx=0, dy=0) == PALETTE["landing_zone"]  # margin of scale // 8 px
    assert len(set(PALETTE["uav"])) == 6
    assert cell(render_rgb(tiny_state(), scale=1), 2, 0, 1) == PALETTE["uav"][0]


def test_landed_and_crashed_markers():
    state = tiny_state()
    # UAV 0 lands where it is; UAV 1 moves +y to (0, 2) off the zone.
    state, res = step(state, np.array([[Action.LAND, Action.PLUS_Y, 0, 0, 0, 0]]), CONFIG)
    assert res.landed[0, 0] and not res.landed[0, 1]
    state = state.replace(energy=state.energy.copy())
    state.energy[0, 1] = 1                                          # runs dry on the next step
    state, res = step(state, np.array([[0, Action.HOVER, 0, 0, 0, 0]]), CONFIG)
    assert res.crashed[0, 1]
    img = render_rgb(state, scale=8)
    assert cell(img, 2, 0, 8, dx=0, dy=3) == PALETTE["uav"][0]      # outline of the landed UAV
    assert cell(img, 2, 0, 8) == PALETTE["landing_zone"]            # hollow: the zone shows through
    assert cell(img, 0, 2, 8, dx=3, dy=3) == PALETTE["uav"][1]      # on the X of the crashed UAV
    assert cell(img, 0, 2, 8, dx=1, dy=4) == PALETTE["crashed"]     # off the X: red background


def test_active_uav_drawn_over_landed_one():
    state = tiny_state()
    state, _ = step(state, np.array([[Action.LAND, 0, 0, 0, 0, 0]]), CONFIG)   # UAV 0 lands at (2, 0)
    state, _ = step(state, np.array([[0, Action.PLUS_X, 0, 0, 0, 0]]), CONFIG)  # UAV 1 -> (1, 1)
    state, res = step(state, np.array([[0, Action.MINUS_Y, 0, 0, 0, 0]]), CONFIG)  # -> (1, 0)
    state, res = step(state, np.array([[0, Action.PLUS_X, 0, 0, 0, 0]]), CONFIG)   # onto the landed UAV
    assert not res.replaced[0, 1] and tuple(state.position[0, 1]) == (2, 0)
    assert cell(render_rgb(state, scale=8), 2, 0, 8) == PALETTE["uav"][1]


@pytest.mark.parametrize("kwargs, name", [({"scale": 0}, "scale"), ({"scale": 2.5}, "scale"),
                                          ({"env_index": 1}, "env_index"), ({"env_index": -1}, "env_index")])
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        render_rgb(tiny_state(), **kwargs)
    with pytest.raises(ValueError, match="state"):
        render_rgb(np.zeros((M, M)))
