"""Observation of each UAV (docs/spec.md §7): six M x M channels shared by the team, and its own energy.

All six map channels are the same for every UAV of an environment; what differs per UAV is the scalar
and, once map processing centres the map (agents/), its own position. Maps are indexed [c, y, x].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import WorldConfig
from .state import EnvState

CHANNELS = ("no_fly", "known_obstacles", "landing_zone", "explored", "active_uavs", "uav_energy")
PAD_VALUES = (1.0, 1.0, 0.0, 0.0, 0.0, 0.0)
"""Value of each channel outside the map (used by map centering)."""
NUM_CHANNELS = len(CHANNELS)


@dataclass(frozen=True)
class Observation:
    maps: np.ndarray      # [E, 6, M, M] float32  channels of CHANNELS, shared by an env's UAVs
    energy: np.ndarray    # [E, U] float32        own energy / config.energy_scale
    position: np.ndarray  # [E, U, 2] int64       own (x, y) cell, from the localisation module
    active: np.ndarray    # [E, U] bool           which UAVs act (only they need an action)


def observe(state: EnvState, config: WorldConfig) -> Observation:
    """Unprocessed observations of every UAV slot of every environment."""
    e, m = state.num_envs, state.size
    maps = np.zeros((e, 6, m, m), dtype=np.float32)
    maps[:, 1] = state.explored & state.obstacles
    maps[:, 2] = state.landing
    maps[:, 3] = state.explored
    env, uav = np.nonzero(state.active)
    x, y = state.position[env, uav, 0], state.position[env, uav, 1]
    maps[env, 4, y, x] = 1.0
    maps[env, 5, y, x] = state.energy[env, uav] / config.energy_scale
    energy = np.where(state.active, state.energy / config.energy_scale, 0.0).astype(np.float32)
    return Observation(maps=maps, energy=energy, position=state.position.copy(), active=state.active.copy())
