"""Episode metrics (docs/spec.md §6) as pure functions of an `EnvState`; each returns one value per env [E]."""
from __future__ import annotations

import numpy as np

from .state import EnvState


def exploration_rate(state: EnvState) -> np.ndarray:
    """Explored explorable cells / explorable cells, in [0, 1]."""
    num = (state.explored & state.explorable).sum(axis=(1, 2))
    return num / np.maximum(state.explorable.sum(axis=(1, 2)), 1)


def coverage_all(state: EnvState) -> np.ndarray:
    """Explored cells / M^2, in [0, 1]."""
    return state.explored.sum(axis=(1, 2)) / state.size ** 2


def returned_uavs(state: EnvState) -> np.ndarray:
    """UAVs that landed in the landing zone."""
    return state.returned.sum(axis=1)


def launched_uavs(state: EnvState) -> np.ndarray:
    return state.present.sum(axis=1)


def crashed_uavs(state: EnvState) -> np.ndarray:
    return state.crashed.sum(axis=1)


def return_rate(state: EnvState) -> np.ndarray:
    """Per-episode returned / launched (tables pool UAVs over episodes instead)."""
    return returned_uavs(state) / np.maximum(launched_uavs(state), 1)


def steps(state: EnvState) -> np.ndarray:
    return state.t.copy()


def safety_interventions(state: EnvState) -> np.ndarray:
    return state.safety_interventions.sum(axis=1)


def energy_left_at_landing(state: EnvState) -> np.ndarray:
    """Mean remaining energy of the returned UAVs (steps); NaN when none returned."""
    n = state.returned.sum(axis=1)
    total = np.where(state.returned, state.energy, 0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def penalty_paid(state: EnvState) -> np.ndarray:
    """Total landing-failure penalty of the team (<= 0)."""
    return state.penalty_paid.sum(axis=1)


METRICS = {
    "exploration_rate": exploration_rate,
    "coverage_all": coverage_all,
    "returned": returned_uavs,
    "launched": launched_uavs,
    "crashed": crashed_uavs,
    "steps": steps,
    "safety_interventions": safety_interventions,
    "energy_left_at_landing": energy_left_at_landing,
    "penalty_paid": penalty_paid,
}


def episode_metrics(state: EnvState) -> dict[str, np.ndarray]:
    """Every metric of METRICS, each [E]."""
    return {name: fn(state) for name, fn in METRICS.items()}


def crash_positions(state: EnvState) -> list[list[tuple[int, int]]]:
    """Per env, the (x, y) cells where UAVs ran dry."""
    return [[tuple(int(v) for v in state.position[e, i]) for i in np.flatnonzero(state.crashed[e])]
            for e in range(state.num_envs)]
