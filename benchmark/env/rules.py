"""The rules of the world as small batched functions (docs/spec.md §3–§5). Shapes: E envs, U UAV slots."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from .config import RewardConfig
from .state import ACTION_DELTAS, Action, EnvState


def validate_actions(actions, num_envs: int, max_uavs: int) -> np.ndarray:
    """actions: [E, U] ints in 0..5 (entries of inactive slots are ignored but must be valid too)."""
    arr = actions if isinstance(actions, np.ndarray) else np.asarray(actions)
    if arr.shape != (num_envs, max_uavs):
        raise ValueError(f"actions must have shape (envs, uavs)=({num_envs}, {max_uavs}); got {arr.shape}")
    if arr.dtype != np.int64:
        if arr.dtype.kind not in "iu" and (arr.dtype.kind == "b" or not np.array_equal(arr, np.round(arr))):
            raise ValueError(f"actions must be integers in 0..5 (Action); got dtype {arr.dtype}")
        arr = arr.astype(np.int64)
    if (arr.view(np.uint64) > 5).any():  # negatives wrap to huge unsigned values
        raise ValueError(f"actions must be in 0..5 (Action: {', '.join(a.name for a in Action)}); "
                         f"got values in [{arr.min()}, {arr.max()}]")
    return arr


@lru_cache(maxsize=8)
def _lower_triangle(u: int) -> np.ndarray:
    return np.tril(np.ones((u, u), dtype=bool), k=-1)  # [i, j] True where j < i


@lru_cache(maxsize=8)
def _no_claim(u: int) -> np.ndarray:
    return -1 - np.arange(u)  # distinct negative "cells" for UAVs that do not move


_HOVER, _LAND = int(Action.HOVER), int(Action.LAND)
_IS_MOVE = np.array([a in (Action.PLUS_X, Action.PLUS_Y, Action.MINUS_X, Action.MINUS_Y) for a in Action])


@lru_cache(maxsize=16)
def env_offsets(num_envs: int, stride: int) -> np.ndarray:
    """[E, 1] offsets e*stride that turn per-env flat indices into indices of the raveled batch."""
    return (np.arange(num_envs, dtype=np.int64) * stride)[:, None]


@lru_cache(maxsize=8)
def move_table(size: int) -> np.ndarray:
    """[M*M, 6] flat target cell (y*M + x) of each action from each cell; M*M means off the map."""
    y, x = np.divmod(np.arange(size * size), size)
    tx, ty = x[:, None] + ACTION_DELTAS[:, 0], y[:, None] + ACTION_DELTAS[:, 1]
    inside = (tx >= 0) & (tx < size) & (ty >= 0) & (ty < size)
    return np.where(inside, ty * size + tx, size * size)


def wall_map(obstacles: np.ndarray) -> np.ndarray:
    """[E, M*M+1] bool: the obstacle map flattened (y*M + x), plus a last always-True 'off the map' entry."""
    e = obstacles.shape[0]
    return np.concatenate([obstacles.reshape(e, -1), np.ones((e, 1), dtype=bool)], axis=1)


def flat_cells(position: np.ndarray, size: int) -> np.ndarray:
    """[E, U] flat cell index y*M + x of (x, y) positions [E, U, 2]."""
    return position[..., 1] * size + position[..., 0]


def safety_controller(state: EnvState, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 13 plus docs/spec.md §3. Returns (applied [E, U] int64, replaced [E, U] bool) for active UAVs.

    A move is replaced by hover when it leaves the map, enters an obstacle, enters the current cell of
    another active UAV, or targets the same free cell as a lower-index UAV's valid move; a landing
    outside the landing zone is replaced by hover. Inactive UAVs get hover and are never `replaced`.
    """
    e, u = actions.shape
    m = state.size
    active = state.active
    here = flat_cells(state.position, m)
    target = move_table(m)[here, actions]                               # M*M = off the map
    is_move = _IS_MOVE[actions]
    blocked = state.walls.ravel()[target + env_offsets(e, m * m + 1)]   # obstacle or off the map
    others = np.where(active, here, -1)
    occupied = (target[:, :, None] == others[:, None, :]).any(axis=2)   # moves never target their own cell
    valid_move = is_move & active & ~blocked & ~occupied
    # Same-target conflict: among valid moves into one cell, only the lowest index moves.
    claim = np.where(valid_move, target, _no_claim(u))
    conflict = ((claim[:, :, None] == claim[:, None, :]) & _lower_triangle(u)).any(axis=2)
    bad_land = (actions == _LAND) & ~state.landing.ravel()[here + env_offsets(e, m * m)]
    replaced = active & ((is_move & (~valid_move | conflict)) | bad_land)
    applied = np.where(replaced | ~active, _HOVER, actions)
    return applied, replaced


@lru_cache(maxsize=8)
def footprint_table(size: int, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per cell c = y*M + x: the flat cells of its (2r+1)^2 footprint [M*M, K] and which are on the map.

    Off-map entries point at c itself and are marked invalid, so lookups never leave the array.
    """
    r = np.arange(-radius, radius + 1)
    dx, dy = (a.ravel() for a in np.meshgrid(r, r, indexing="xy"))
    y, x = np.divmod(np.arange(size * size), size)
    fx, fy = x[:, None] + dx, y[:, None] + dy
    valid = (fx >= 0) & (fx < size) & (fy >= 0) & (fy < size)
    cells = np.where(valid, fy * size + fx, (y * size + x)[:, None])
    return cells, valid


def sense(explored: np.ndarray, position: np.ndarray, scanning: np.ndarray, radius: int):
    """Scan every scanning UAV's footprint into the joint explored map.

    explored: [E, M, M] bool (before the step); position: [E, U, 2] (x, y); scanning: [E, U] bool.
    Returns (new explored [E, M, M], newly [E, U] int64): `newly[e, i]` counts cells of UAV i's
    footprint that were unexplored before this step, so two UAVs revealing one cell in the same step
    are both credited (docs/spec.md §5).
    """
    e, m = explored.shape[0], explored.shape[-1]
    table, on_map = footprint_table(m, radius)
    here = flat_cells(position, m)
    cells = table[here] + env_offsets(e, m * m)[:, :, None]             # [E, U, K] into the raveled batch
    valid = on_map[here] & scanning[..., None]
    flat = explored.ravel()
    newly = (valid & ~flat[cells]).sum(axis=2)
    out = flat.copy()
    out[cells[valid]] = True
    return out.reshape(explored.shape), newly


def landing_failure_penalty(state: EnvState, position: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    """gamma of Eq. 16 for a UAV that ran dry at `position` [E, U, 2] (x, y): [E, U] float64, <= 0."""
    if cfg.penalty == "constant":
        return np.full(position.shape[:2], -cfg.constant_penalty)
    if cfg.penalty == "shortest_path":
        env = np.arange(position.shape[0])[:, None]
        d = state.distance[env, position[..., 1], position[..., 0]].astype(np.float64)
        return -cfg.distance_multiplier * np.maximum(d, 0.0)
    diff = position - state.landing_center[:, None, :]
    if cfg.penalty == "euclidean":
        return -cfg.distance_multiplier * np.sqrt((diff ** 2).sum(axis=-1))
    return -cfg.distance_multiplier * np.abs(diff).sum(axis=-1)  # manhattan


def reward_terms(cfg: RewardConfig, newly: np.ndarray, replaced: np.ndarray, active: np.ndarray,
                 failure: np.ndarray) -> dict[str, np.ndarray]:
    """Eq. 14 term by term, each [E, U] float64; their sum is the reward. `failure` is gamma (0 if none)."""
    return {
        "explore": cfg.alpha * newly * active,
        "safety": np.where(replaced, cfg.safety_penalty, 0.0),   # where, not a product: no -0.0
        "landing_failure": failure,
        "energy": np.where(active, cfg.energy_penalty, 0.0),
    }
