"""RGB frames of one environment of an `EnvState`, pure numpy (colours after the paper's Fig. 2).

The frame is an array [y, x] like the maps: row 0 is y = 0 at the top, so the y axis points down.
Each cell is a `scale` x `scale` block of pixels.

Cells: unexplored cells are dark grey, whatever they hold (an obstacle nobody has seen looks
unexplored); explored free cells are light; known obstacles are grey; the landing zone is purple
(it is known from the start). UAVs, one blue-ish colour per slot index (`PALETTE["uav"][i]`):
an active UAV fills its cell (less a margin of scale // 8 pixels); a landed UAV is a hollow square outline (the purple landing cell shows
through); a crashed UAV is an X in its colour on a red cell. Active UAVs are drawn last, on top of
landed or crashed ones that share their cell. The markers need scale >= 3 to be told apart.
"""
from __future__ import annotations

import numpy as np

from .state import EnvState

PALETTE: dict = {
    "unexplored": (64, 64, 64),        # dark grey: not yet seen (obstacles included)
    "explored": (235, 235, 235),       # light: explored free cell
    "obstacle": (150, 150, 150),       # grey: known (explored) obstacle
    "landing_zone": (128, 48, 160),    # purple: start / landing zone
    "crashed": (200, 40, 40),          # red: background of the cell where a UAV ran dry
    "uav": (                           # blue-ish, one per UAV slot index 0..5
        (30, 90, 255),
        (0, 180, 255),
        (20, 30, 150),
        (0, 200, 190),
        (110, 80, 255),
        (70, 140, 200),
    ),
}
"""Colours as (R, G, B) uint8 triples; "uav" holds one colour per UAV slot index."""


def _rgb(colour) -> np.ndarray:
    return np.asarray(colour, dtype=np.uint8)


def cell_colours(state: EnvState, env_index: int = 0) -> np.ndarray:
    """[M, M, 3] uint8 terrain colour of every cell of environment `env_index` (no UAVs)."""
    explored = state.explored[env_index]
    obstacles = state.obstacles[env_index]
    out = np.empty(explored.shape + (3,), dtype=np.uint8)
    out[...] = _rgb(PALETTE["unexplored"])
    out[explored & ~obstacles] = _rgb(PALETTE["explored"])
    out[explored & obstacles] = _rgb(PALETTE["obstacle"])
    out[state.landing[env_index]] = _rgb(PALETTE["landing_zone"])
    return out


def render_rgb(state: EnvState, env_index: int = 0, scale: int = 8) -> np.ndarray:
    """Frame of environment `env_index`: [M*scale, M*scale, 3] uint8, indexed [y, x] (y down)."""
    if not isinstance(state, EnvState):
        raise ValueError(f"state must be an EnvState; got {type(state).__name__}")
    if isinstance(env_index, bool) or not isinstance(env_index, (int, np.integer)) \
            or not 0 <= int(env_index) < state.num_envs:
        raise ValueError(f"env_index={env_index!r} must be an integer in 0..{state.num_envs - 1}")
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or int(scale) < 1:
        raise ValueError(f"scale={scale!r} must be an integer >= 1")
    e, s = int(env_index), int(scale)
    img = np.repeat(np.repeat(cell_colours(state, e), s, axis=0), s, axis=1)
    uav_colours = PALETTE["uav"]
    border = max(1, s // 8)
    diag = np.arange(s)
    slots = np.flatnonzero(state.present[e])
    # Inactive markers first, active UAVs on top.
    for i in slots:
        x, y = (int(v) for v in state.position[e, i])
        block = img[y * s:(y + 1) * s, x * s:(x + 1) * s]        # view into img
        colour = _rgb(uav_colours[i % len(uav_colours)])
        if state.returned[e, i]:
            block[:border], block[-border:], block[:, :border], block[:, -border:] = colour, colour, colour, colour
        elif state.crashed[e, i]:
            block[...] = _rgb(PALETTE["crashed"])
            block[diag, diag] = colour
            block[diag, s - 1 - diag] = colour
    for i in slots:
        if state.active[e, i]:
            x, y = (int(v) for v in state.position[e, i])
            inset = s // 8                                           # keeps neighbouring UAVs apart
            img[y * s + inset:(y + 1) * s - inset, x * s + inset:(x + 1) * s - inset] = \
                _rgb(uav_colours[i % len(uav_colours)])
    return img
